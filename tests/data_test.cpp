// Dataset loaders: the HumanML3D folder format (captions, segment cuts, filters, errors), cropping and
// batching, Bandai-Namco clip names, generated captions, the Bandai split, and the feature cache.
#include <fcm/data/bandai.hpp>
#include <fcm/data/cache.hpp>
#include <fcm/data/captions.hpp>
#include <fcm/data/humanml3d.hpp>
#include <fcm/io/npy.hpp>

#include "support/paths.hpp"

#include <catch2/catch.hpp>

#include "support/temp_dir.hpp"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <string>
#include <vector>

namespace fs = std::filesystem;
using Catch::Matchers::Contains;
using fcm::FormatError;
using fcm::Index;
using fcm::Matrix;
using fcm::Rng;
using fcm::RowVector;
using fcm::motion::Normalizer;  // the representation's; the Batcher takes it
using namespace fcm::data;

namespace {

struct TempDir : fcm::test::TempDir {
  TempDir() : fcm::test::TempDir("fcm-data-test") {}
};


void write_text(const fs::path& p, const std::string& text) {
  fs::create_directories(p.parent_path());
  std::ofstream f(p, std::ios::binary);
  f << text;
}

Matrix<float> random_motion(Index frames, Rng& rng, Index dim = kHumanML3DDim) {
  Matrix<float> m(frames, dim);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<float>(rng.normal());
  return m;
}

template <class E, class F>
std::string message_of(F&& f) {
  try {
    f();
  } catch (const E& e) {
    return e.what();
  }
  FAIL("the expected exception was not thrown");
  return {};
}

// A HumanML3D root written exactly as the original files are: new_joint_vecs/<id>.npy, texts/<id>.txt,
// split files. The clips exercise every rule of the loader.
struct Hml3dFolder {
  TempDir dir;
  std::map<std::string, Matrix<float>> motions;

  void add(const std::string& id, Index frames, const std::string& text, Rng& rng) {
    motions[id] = random_motion(frames, rng);
    fcm::save_npy(dir / ("new_joint_vecs/" + id + ".npy"), motions[id]);
    write_text(dir / ("texts/" + id + ".txt"), text);
  }

  Hml3dFolder() {
    Rng rng(7);
    fs::create_directories(dir / "new_joint_vecs");
    // Two whole-clip captions, segments with truncating cuts, one too short, one past the end, a NaN start,
    // a blank line, CRLF line ends.
    add("000001", 120,
        "a person walks forward.#a/DET person/NOUN walk/VERB forward/ADV#0.0#0.0\r\n"
        "someone strolls ahead#someone/PRON stroll/VERB ahead/ADV#0.0#0.0\r\n"
        "a person raises both arms#a/DET person/NOUN raise/VERB both/DET arm/NOUN#1.33#4.99\r\n"
        "a short bit#a/DET short/ADJ bit/NOUN#0.5#2.0\r\n"
        "\r\n"
        "the person keeps walking#the/DET person/NOUN keep/VERB walk/VERB#2.0#100.0\r\n"
        "starting at nan#start/VERB at/ADP nan/NOUN#nan#3.0\r\n",
        rng);
    add("000002", 30, "too short a clip#too/ADV short/ADJ a/DET clip/NOUN#0.0#0.0\n", rng);
    // 200 frames fails T < 200: with the original's whole-clip filter, its 100-frame segment goes too.
    add("000003", 200, "a long clip#a/DET long/ADJ clip/NOUN#0.0#0.0\nits middle#its/PRON middle/NOUN#0.0#5.0\n", rng);
    add("000004", 199, "the longest kept clip#the/DET long/ADJ keep/VERB clip/NOUN#0.0#0.0\n", rng);
    // Only a segment caption: the segment is an entry, the whole clip is not.
    add("M000005", 80, "a mirrored segment#a/DET mirror/VERB segment/NOUN#1.0#3.5\n", rng);
    // NaN in both time fields reads as 0#0, the whole clip.
    add("000006", 64, "a nan clip#a/DET nan/NOUN clip/NOUN#nan#nan\n", rng);
    write_text(dir / "train.txt", "000001\n000002\n000003\n\n000004\r\nM000005\n000006\n");
    write_text(dir / "test.txt", "000004\n");
  }
};

std::vector<std::string> ids_of(const HumanML3DDataset& ds) {
  std::vector<std::string> out;
  for (const auto& e : ds.entries()) out.push_back(e.id);
  return out;
}

const MotionEntry& find_entry(const HumanML3DDataset& ds, const std::string& id) {
  for (const auto& e : ds.entries())
    if (e.id == id) return e;
  FAIL("no entry " << id);
  return ds.entries().front();
}

size_t index_of(const HumanML3DDataset& ds, const std::string& id) {
  for (size_t i = 0; i < ds.size(); ++i)
    if (ds.id(i) == id) return i;
  FAIL("no entry " << id);
  return 0;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// HumanML3D

TEST_CASE("HumanML3D: a folder in the original format loads its captions, tokens and exact frames", "[data][humanml3d]") {
  Hml3dFolder f;
  for (bool lazy : {false, true}) {
    HumanML3DConfig cfg;
    cfg.lazy = lazy;
    HumanML3DDataset ds(f.dir.path, "train", cfg);
    CHECK(ids_of(ds) == std::vector<std::string>{"000001", "000001#3", "000001#6", "000001#7", "000004", "M000005#1", "000006"});
    CHECK(ds.dim() == 263);
    CHECK(ds.file_count() == 4);
    CHECK(ds.skipped().empty());

    const MotionEntry& whole = find_entry(ds, "000001");
    REQUIRE(whole.captions.size() == 2);
    CHECK(whole.captions[0].text == "a person walks forward.");
    CHECK(whole.captions[0].tokens == std::vector<Token>{{"a", "DET"}, {"person", "NOUN"}, {"walk", "VERB"}, {"forward", "ADV"}});
    CHECK(whole.captions[1].text == "someone strolls ahead");
    CHECK_FALSE(whole.segment());
    CHECK(whole.length() == 120);

    const MotionEntry& seg = find_entry(ds, "000001#3");
    CHECK(seg.segment());
    REQUIRE(seg.captions.size() == 1);
    CHECK(seg.captions[0].text == "a person raises both arms");
    CHECK(seg.captions[0].tokens.back() == Token{"arm", "NOUN"});

    for (size_t i = 0; i < ds.size(); ++i) {
      const MotionEntry& e = ds.entry(i);
      const Matrix<float> m = ds.motion(i);
      REQUIRE(m.rows() == e.length());
      REQUIRE(m.cols() == 263);
      CHECK(m == f.motions.at(e.file_id).middleRows(e.begin, e.length()));  // bit-exact float round trip
    }
  }
  HumanML3DDataset test(f.dir.path, "test");
  CHECK(ids_of(test) == std::vector<std::string>{"000004"});
}

TEST_CASE("HumanML3D: segment cuts are int(start*20) to int(end*20) (end excluded), clamped to the clip, and the filter 40 <= T < 200 applies after cutting", "[data][humanml3d]") {
  Hml3dFolder f;
  HumanML3DDataset ds(f.dir.path, "train");
  // 1.33 s * 20 = 26.6 -> 26; 4.99 s * 20 = 99.8 -> 99.
  CHECK(find_entry(ds, "000001#3").begin == 26);
  CHECK(find_entry(ds, "000001#3").end == 99);
  // 0.5#2.0 = frames 10..40, 30 frames: dropped. 2.0#100.0 runs past the end: frames 40..120.
  CHECK(find_entry(ds, "000001#6").begin == 40);
  CHECK(find_entry(ds, "000001#6").end == 120);
  // A NaN start reads as 0: frames 0..60, still a segment because its end is not 0.
  CHECK(find_entry(ds, "000001#7").begin == 0);
  CHECK(find_entry(ds, "000001#7").end == 60);
  CHECK(find_entry(ds, "000006").length() == 64);
  CHECK(find_entry(ds, "M000005#1").begin == 20);
  CHECK(find_entry(ds, "M000005#1").end == 70);
  // 30 frames < 40 and 200 frames (not < 200) are dropped; 199 is kept.
  const auto ids = ids_of(ds);
  CHECK(std::count(ids.begin(), ids.end(), "000002") == 0);
  CHECK(std::count(ids.begin(), ids.end(), "000003") == 0);
  CHECK(std::count(ids.begin(), ids.end(), "000003#2") == 0);
  CHECK(std::count(ids.begin(), ids.end(), "000001#4") == 0);
  CHECK(find_entry(ds, "000004").length() == 199);

  SECTION("without the whole-clip filter, a segment of an over-long clip is kept on its own length") {
    HumanML3DConfig cfg;
    cfg.filter_full_clip = false;
    HumanML3DDataset all(f.dir.path, "train", cfg);
    CHECK(find_entry(all, "000003#2").length() == 100);
    const auto all_ids = ids_of(all);
    CHECK(std::count(all_ids.begin(), all_ids.end(), "000003") == 0);
  }
  SECTION("KIT-ML's limit (24 frames) keeps the 30-frame clip and segment") {
    HumanML3DConfig cfg;
    cfg.min_length = 24;
    HumanML3DDataset kit(f.dir.path, "train", cfg);
    CHECK(find_entry(kit, "000002").length() == 30);
    CHECK(find_entry(kit, "000001#4").length() == 30);
  }
}

TEST_CASE("HumanML3D: bad files raise FormatError naming the file and the line", "[data][humanml3d]") {
  Hml3dFolder f;
  const auto load = [&] { HumanML3DDataset ds(f.dir.path, "train"); };
  const fs::path txt = f.dir / "texts/000004.txt";
  const std::string good4 = "the longest kept clip#the/DET long/ADJ keep/VERB clip/NOUN#0.0#0.0\n";

  SECTION("features with the wrong number of columns") {
    Rng rng(1);
    fcm::save_npy(f.dir / "new_joint_vecs/000004.npy", random_motion(50, rng, 262));
    const std::string m = message_of<FormatError>(load);
    CHECK_THAT(m, Contains("000004.npy") && Contains("[50, 262]") && Contains("[T, 263]"));
  }
  SECTION("features that are not 2-d") {
    Rng rng(1);
    const Matrix<float> m3 = random_motion(50, rng);
    fcm::save_npy(f.dir / "new_joint_vecs/000004.npy", m3, {50, 263, 1});
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.npy") && Contains("[50, 263, 1]"));
  }
  SECTION("NaN in the features") {
    Matrix<float> m = f.motions["000004"];
    m(3, 5) = std::nanf("");
    fcm::save_npy(f.dir / "new_joint_vecs/000004.npy", m);
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.npy") && Contains("nan"));
  }
  SECTION("a line with three fields") {
    write_text(txt, good4 + "no times here#no/DET time/NOUN here/ADV\n");
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.txt' line 2") && Contains("expected 4 fields"));
  }
  SECTION("a token without its tag") {
    write_text(txt, "\n" + good4 + "a caption#a/DET caption#0.0#0.0\n");
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.txt' line 3") && Contains("'caption'") && Contains("word/POS"));
  }
  SECTION("a time that is not a number, and a negative time") {
    write_text(txt, "a caption#a/DET#zero#0.0\n");
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.txt' line 1") && Contains("'start'") && Contains("zero"));
    write_text(txt, good4 + good4 + "a caption#a/DET#0.0#-1.5\n");
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.txt' line 3") && Contains("'end'"));
  }
  SECTION("an empty caption, and a text file without captions") {
    write_text(txt, "#a/DET#0.0#0.0\n");
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.txt' line 1") && Contains("caption"));
    write_text(txt, "\n\n");
    CHECK_THAT(message_of<FormatError>(load), Contains("000004.txt") && Contains("no caption lines"));
  }
  SECTION("a motion or text file listed in the split but missing") {
    fs::remove(f.dir / "new_joint_vecs/000003.npy");
    CHECK_THAT(message_of<FormatError>(load), Contains("train.txt' line 3") && Contains("'000003'") && Contains("000003.npy"));
    Rng rng(2);
    fcm::save_npy(f.dir / "new_joint_vecs/000003.npy", random_motion(120, rng));
    fs::remove(f.dir / "texts/000006.txt");
    CHECK_THAT(message_of<FormatError>(load), Contains("train.txt' line 7") && Contains("000006.txt") && Contains("does not exist"));
  }
  SECTION("a split file listing an id twice, and a missing split file") {
    write_text(f.dir / "val.txt", "000001\n000004\n000001\n");
    CHECK_THAT(message_of<FormatError>([&] { HumanML3DDataset ds(f.dir.path, "val"); }), Contains("val.txt' line 3") && Contains("twice"));
    CHECK_THAT(message_of<fcm::IoError>([&] { HumanML3DDataset ds(f.dir.path, "nope"); }), Contains("nope.txt"));
  }
  SECTION("strict = false skips the bad file, says why, and loads the rest") {
    write_text(txt, "broken\n");
    HumanML3DConfig cfg;
    cfg.strict = false;
    HumanML3DDataset ds(f.dir.path, "train", cfg);
    REQUIRE(ds.skipped().size() == 1);
    CHECK_THAT(ds.skipped()[0], Contains("000004.txt' line 1"));
    CHECK(ids_of(ds) == std::vector<std::string>{"000001", "000001#3", "000001#6", "000001#7", "M000005#1", "000006"});
  }
  SECTION("lazy loading validates shapes up front and notices a file that changed later") {
    HumanML3DConfig cfg;
    cfg.lazy = true;
    HumanML3DDataset ds(f.dir.path, "train", cfg);
    Rng rng(3);
    fcm::save_npy(f.dir / "new_joint_vecs/000004.npy", random_motion(150, rng));
    CHECK_THAT(message_of<FormatError>([&] { (void)ds.motion(index_of(ds, "000004")); }), Contains("000004.npy") && Contains("changed"));
  }
}

TEST_CASE("HumanML3D: the seeded order is a permutation, reproducible, and seed-dependent", "[data][humanml3d]") {
  Hml3dFolder f;
  HumanML3DDataset ds(f.dir.path, "train");
  const auto a = ds.shuffled(11), b = ds.shuffled(11);
  CHECK(a == b);
  auto sorted = a;
  std::sort(sorted.begin(), sorted.end());
  for (size_t i = 0; i < sorted.size(); ++i) CHECK(sorted[i] == i);
  // 7 entries: 5040 orders; a handful of seeds cannot all agree by chance.
  std::set<std::vector<size_t>> orders;
  for (std::uint64_t s = 0; s < 8; ++s) orders.insert(ds.shuffled(s));
  CHECK(orders.size() >= 6);
  // Fisher-Yates on fcm::Rng is uniform: each position takes each value about equally often.
  std::vector<int> first(10, 0);
  Rng rng(5);
  for (int k = 0; k < 5000; ++k) ++first[shuffled_indices(10, rng)[0]];
  for (int c : first) CHECK(std::abs(c - 500) < 100);
}

TEST_CASE("HumanML3D: the evaluator's token wrapping (sos/eos/unk to 22)", "[data][humanml3d]") {
  const std::vector<Token> three{{"a", "DET"}, {"man", "NOUN"}, {"walk", "VERB"}};
  const EvaluatorText t = evaluator_tokens(three);
  CHECK(t.sent_len == 5);
  REQUIRE(t.tokens.size() == 22);
  CHECK(t.tokens[0].str() == "sos/OTHER");
  CHECK(t.tokens[3].str() == "walk/VERB");
  CHECK(t.tokens[4].str() == "eos/OTHER");
  CHECK(t.tokens[21].str() == "unk/OTHER");
  const EvaluatorText l = evaluator_tokens(std::vector<Token>(25, Token{"x", "NOUN"}));
  CHECK(l.sent_len == 22);
  CHECK(l.tokens.size() == 22);
  CHECK(l.tokens[21].str() == "eos/OTHER");
}

// ---------------------------------------------------------------------------------------------------
// Cropping and batching

TEST_CASE("choose_crop: multiples of 4, one unit shorter a third of the time, at most 196, uniform offsets", "[data][batch]") {
  Rng rng(9);
  const CropConfig cfg;
  std::map<Index, int> lengths;
  std::set<Index> offsets;
  for (int k = 0; k < 3000; ++k) {
    const Crop c = choose_crop(150, cfg, rng);
    ++lengths[c.length];
    REQUIRE(c.offset >= 0);
    REQUIRE(c.offset + c.length <= 150);
    offsets.insert(c.offset);
  }
  REQUIRE(lengths.size() == 2);
  CHECK(std::abs(lengths[148] / 3000.0 - 2.0 / 3.0) < 0.04);  // single: 150 // 4 * 4
  CHECK(std::abs(lengths[144] / 3000.0 - 1.0 / 3.0) < 0.04);  // double: (150 // 4 - 1) * 4
  CHECK(offsets.count(0) == 1);
  CHECK(offsets.count(6) == 1);  // randint is inclusive: the last window is reachable
  for (int k = 0; k < 50; ++k) CHECK(choose_crop(250, cfg, rng).length == 196);
  CHECK(choose_crop(3, cfg, rng).length == 3);
  CropConfig fixed;
  fixed.random = false;
  const Crop c = choose_crop(150, fixed, rng);
  CHECK(c.offset == 0);
  CHECK(c.length == 148);
}

TEST_CASE("Batcher: padded (B*T, 263) batches, normalised real rows, zero padding, aligned captions", "[data][batch]") {
  Hml3dFolder f;
  HumanML3DDataset ds(f.dir.path, "train");
  Rng srng(21);
  RowVector<double> mean(263), std_(263);
  for (Index j = 0; j < 263; ++j) {
    mean(j) = srng.normal();
    std_(j) = srng.uniform(0.5, 2.0);
  }
  const Normalizer norm(mean, std_);
  BatchConfig cfg;
  cfg.batch_size = 4;
  Batcher<HumanML3DDataset> batcher(ds, cfg, &norm);

  std::vector<size_t> idx(ds.size());
  for (size_t i = 0; i < idx.size(); ++i) idx[i] = i;
  const Batch b = batcher.make(idx, 3, 0);
  const Index B = static_cast<Index>(idx.size());
  Index longest = 0;
  for (const Crop& c : b.crops) longest = std::max(longest, c.length);
  REQUIRE(b.padding.batch == B);
  REQUIRE(b.padding.time == longest);
  REQUIRE(b.motion.rows() == B * longest);
  REQUIRE(b.motion.cols() == 263);
  for (Index s = 0; s < B; ++s) {
    const size_t i = idx[static_cast<size_t>(s)];
    const Crop& c = b.crops[static_cast<size_t>(s)];
    CHECK(b.padding.length(s) == c.length);
    CHECK(c.length % 4 == 0);
    CHECK(b.ids[static_cast<size_t>(s)] == ds.id(i));
    const Matrix<float> want = norm.normalized(ds.motion(i).middleRows(c.offset, c.length));
    CHECK((b.motion.middleRows(s * longest, c.length) - want).cwiseAbs().maxCoeff() == 0.0f);
    CHECK(b.motion.middleRows(s * longest + c.length, longest - c.length).isZero(0.0f));
    bool found = false;
    for (const Caption& cap : ds.entry(i).captions)
      if (cap.text == b.captions[static_cast<size_t>(s)] && cap.tokens == b.tokens[static_cast<size_t>(s)]) found = true;
    CHECK(found);
  }
  // The same (epoch, batch) rebuilds the same batch.
  const Batch again = batcher.make(idx, 3, 0);
  CHECK(again.motion == b.motion);
  CHECK(again.captions == b.captions);

  BatchConfig fixed = cfg;
  fixed.pad_to_max = true;
  const Batch p = Batcher<HumanML3DDataset>(ds, fixed, &norm).make(idx, 3, 0);
  CHECK(p.padding.time == 196);
  CHECK(p.motion.rows() == B * 196);

  const Normalizer wrong(RowVector<double>::Ones(10), RowVector<double>::Ones(10));
  CHECK_THROWS_AS(Batcher<HumanML3DDataset>(ds, cfg, &wrong), fcm::ShapeError);
}

namespace {

// Any motion-text source works with the Batcher; this one has many entries of known lengths.
struct FakeSource {
  std::vector<Index> lengths;
  std::vector<std::string> names;
  explicit FakeSource(size_t n) {
    Rng rng(33);
    for (size_t i = 0; i < n; ++i) {
      lengths.push_back(40 + static_cast<Index>(rng.below(160)));
      names.push_back("clip" + std::to_string(i));
    }
  }
  size_t size() const { return lengths.size(); }
  Index dim() const { return 3; }
  Index length(size_t i) const { return lengths[i]; }
  const std::string& id(size_t i) const { return names[i]; }
  Matrix<float> motion(size_t i) const { return Matrix<float>::Constant(lengths[i], 3, static_cast<float>(i)); }
  Caption pick_caption(size_t i, Rng&) const { return Caption{names[i], {}}; }
};

}  // namespace

TEST_CASE("Batcher: every entry once per epoch, length buckets, deterministic plans", "[data][batch]") {
  const FakeSource src(203);
  BatchConfig cfg;
  cfg.batch_size = 16;
  cfg.seed = 5;

  const auto covers_once = [&](const std::vector<std::vector<size_t>>& plan) {
    std::vector<int> seen(src.size(), 0);
    for (const auto& batch : plan)
      for (size_t i : batch) ++seen[i];
    return std::all_of(seen.begin(), seen.end(), [](int c) { return c == 1; });
  };
  const auto padding_of = [&](const Batcher<FakeSource>& b, std::uint64_t epoch) {
    Index pad = 0;
    b.for_each_batch(epoch, [&](const Batch& batch) { pad += batch.padding.rows() - batch.padding.valid_rows(); });
    return pad;
  };

  const Batcher<FakeSource> plain(src, cfg);
  const auto p0 = plain.plan(0);
  CHECK(covers_once(p0));
  CHECK(p0.size() == 13);  // ceil(203 / 16)
  CHECK(p0 == plain.plan(0));
  CHECK(p0 != plain.plan(1));

  BatchConfig bcfg = cfg;
  bcfg.bucket_width = 40;
  const Batcher<FakeSource> bucketed(src, bcfg);
  const auto q = bucketed.plan(2);
  CHECK(covers_once(q));
  std::set<Index> first_buckets;
  for (const auto& batch : q) {
    REQUIRE_FALSE(batch.empty());
    CHECK(static_cast<Index>(batch.size()) <= 16);
    for (size_t i : batch) CHECK(bucketed.bucket_of(i) == bucketed.bucket_of(batch.front()));
    first_buckets.insert(bucketed.bucket_of(batch.front()));
  }
  CHECK(first_buckets.size() == 4);  // lengths 40..199 in buckets of 40 frames
  // Batches of one bucket do not come in a block: the batch order is shuffled too.
  bool interleaved = false;
  for (size_t k = 2; k < q.size(); ++k)
    if (bucketed.bucket_of(q[k].front()) != bucketed.bucket_of(q[k - 1].front())) interleaved = true;
  CHECK(interleaved);
  CHECK(padding_of(bucketed, 2) < padding_of(plain, 2) / 2);

  // A sample's rows hold its own values (the fake motion is the index everywhere).
  const Batch b = bucketed.make(q[0], 2, 0);
  for (Index s = 0; s < b.padding.batch; ++s)
    CHECK(b.motion(s * b.padding.time, 0) == static_cast<float>(b.indices[static_cast<size_t>(s)]));

  BatchConfig dcfg = bcfg;
  dcfg.drop_last = true;
  for (const auto& batch : Batcher<FakeSource>(src, dcfg).plan(2)) CHECK(batch.size() == 16);
}

// ---------------------------------------------------------------------------------------------------
// Bandai-Namco: names, captions, split

namespace {

std::vector<fs::path> real_bandai_files() {
  const fs::path root = fcm::test::data_dir() / "bandai";
  std::vector<fs::path> files;
  for (const char* ds : {"dataset-1", "dataset-2"}) {
    const fs::path d = root / ds / "data";
    REQUIRE(fs::is_directory(d));
    for (const auto& e : fs::directory_iterator(d)) files.push_back(e.path());
  }
  std::sort(files.begin(), files.end());
  return files;
}

std::vector<std::string> cfg_labels(const fs::path& file) {
  std::ifstream in(file);
  REQUIRE(in.good());
  std::vector<std::string> out;
  std::string line;
  while (std::getline(in, line)) {
    while (!line.empty() && (line.back() == '\r' || line.back() == ' ')) line.pop_back();
    if (line.empty()) continue;
    const size_t us = line.find('_');
    REQUIRE(us != std::string::npos);
    out.push_back(line.substr(us + 1));  // "dataset-1_walk-back" -> "walk-back"
  }
  return out;
}

}  // namespace

TEST_CASE("Bandai: file names parse into dataset, content, style and take, and malformed names are rejected", "[data][bandai]") {
  const BandaiClip c = parse_bandai_name("/x/dataset-2_walk-turn-left_normal_001.bvh");
  CHECK(c.dataset == "dataset-2");
  CHECK(c.content == "walk-turn-left");
  CHECK(c.style == "normal");
  CHECK(c.take == 1);
  CHECK(c.stem == "dataset-2_walk-turn-left_normal_001");
  CHECK(parse_bandai_name("dataset-1_walk_not-confident_002.json").style == "not-confident");
  for (const char* bad : {"dataset-2_walk_normal.bvh", "dataset-2_walk_normal_001_x.bvh", "data-2_walk_normal_001.bvh",
                          "dataset-2_Walk_normal_001.bvh", "dataset-2_walk__001.bvh", "dataset-2_walk_normal_00a.bvh",
                          "dataset-2_walk_normal_000.bvh"})
    CHECK_THROWS_AS(parse_bandai_name(bad), fcm::FormatError);
  CHECK_THAT(message_of<fcm::FormatError>([] { parse_bandai_name("dataset-2_walk_normal.bvh"); }),
             Contains("dataset-2_walk_normal.bvh") && Contains("<dataset>_<content>_<style>_<take>"));
}

TEST_CASE("Bandai captions: every content and style label of every real file and of both cfg lists has phrasings", "[data][bandai][captions]") {
  const auto files = real_bandai_files();
  REQUIRE(files.size() > 700);
  std::set<std::string> contents, styles;
  const CaptionGenerator gen(1);
  for (const fs::path& p : files) {
    if (p.extension() != ".bvh" && p.extension() != ".json") continue;
    const BandaiClip c = parse_bandai_name(p);
    contents.insert(c.content);
    styles.insert(c.style);
    INFO(p.filename().string());
    REQUIRE(find_content_phrasing(c.content) != nullptr);
    REQUIRE(find_style_phrasing(c.style) != nullptr);
    CHECK_FALSE(gen(c.stem, c.content, c.style, 0).empty());
  }
  CHECK(contents.size() == 17 + 10 - 2);  // "walk" and "run" are in both datasets
  CHECK(styles.size() == 15 + 7 - 3);  // normal, active, feminine are shared
  for (const char* ds : {"dataset-1", "dataset-2"}) {
    const fs::path cfg = fcm::test::data_dir() / "bandai" / ds / "cfg";
    for (const auto& label : cfg_labels(cfg / "content_label.txt")) {
      INFO(ds << " content " << label);
      CHECK(find_content_phrasing(label) != nullptr);
    }
    for (const auto& label : cfg_labels(cfg / "style_label.txt")) {
      INFO(ds << " style " << label);
      CHECK(find_style_phrasing(label) != nullptr);
    }
  }
  CHECK_THROWS_AS(gen("x", "moonwalk", "normal", 0), fcm::ConfigError);
  CHECK_THROWS_AS(gen("x", "walk", "sleepy", 0), fcm::ConfigError);
}

TEST_CASE("Bandai captions vary: every action phrasing, several style phrasings and forms, and the right side", "[data][bandai][captions]") {
  const CaptionGenerator gen(3);
  for (const ContentPhrasing& c : content_phrasings()) {
    INFO("content " << c.label);
    CHECK(c.actions.size() >= 3);
    std::set<size_t> actions;
    std::set<std::string> texts;
    for (std::uint64_t v = 0; v < 300; ++v) {
      const CaptionParts p = gen.parts("dataset-2_" + c.label + "_exhausted_001", c.label, "exhausted", v);
      actions.insert(p.action);
      texts.insert(p.text);
      CHECK(p.text.find('{') == std::string::npos);
      const bool left = p.text.find("left") != std::string::npos, right = p.text.find("right") != std::string::npos;
      if (c.side == Side::left) CHECK((left && !right));
      if (c.side == Side::right) CHECK((right && !left));
      if (c.side == Side::both) CHECK((p.text.find("both") != std::string::npos && !left && !right));
    }
    CHECK(actions.size() == c.actions.size());
    CHECK(texts.size() >= 20);
  }
  for (const StylePhrasing& s : style_phrasings()) {
    INFO("style " << s.label);
    CHECK(s.adverbs.size() + s.manners.size() + s.subjects.size() >= 6);
    std::set<std::string> phrases;
    std::set<CaptionForm> forms;
    int plain = 0;
    for (std::uint64_t v = 0; v < 300; ++v) {
      const CaptionParts p = gen.parts("dataset-1_wave-right-hand_" + s.label + "_001", "wave-right-hand", s.label, v);
      if (!p.style_phrase.empty()) phrases.insert(p.style_phrase);
      forms.insert(p.form);
      if (p.form == CaptionForm::plain) ++plain;
    }
    CHECK(phrases.size() >= 6);
    if (s.neutral) {
      CHECK(plain > 120);  // 3 in 5
    } else {
      CHECK(plain == 0);
      CHECK(forms.size() == 4);
    }
  }
}

TEST_CASE("Bandai captions are a function of (seed, clip, variant)", "[data][bandai][captions]") {
  const CaptionGenerator a(0), b(0), other(1);
  const std::string clip = "dataset-2_wave-right-hand_exhausted_003";
  std::set<std::string> variants;
  int differs = 0;
  for (std::uint64_t v = 0; v < 40; ++v) {
    const std::string t = a(clip, "wave-right-hand", "exhausted", v);
    CHECK(t == b(clip, "wave-right-hand", "exhausted", v));
    variants.insert(t);
    if (t != other(clip, "wave-right-hand", "exhausted", v)) ++differs;
  }
  CHECK(variants.size() >= 30);
  CHECK(differs >= 30);
  // Another take of the same labels gets its own captions.
  CHECK(a(clip, "wave-right-hand", "exhausted", 0) != a("dataset-2_wave-right-hand_exhausted_004", "wave-right-hand", "exhausted", 0));
  // Pinned: fcm::Rng and the hashes are platform-independent, so this string is the same everywhere.
  // (Changing the phrase tables changes it on purpose.)
  CHECK(a(clip, "wave-right-hand", "exhausted", 0) == a.parts(clip, "wave-right-hand", "exhausted", 0).text);
  CHECK(a(clip, "wave-right-hand", "exhausted", 0) == "a person waves the right hand in the air tiredly");
}

TEST_CASE("Bandai split: deterministic, order-independent, and every content with two or more clips is in train and test", "[data][bandai][split]") {
  const auto clips = list_bandai_corpus(fcm::test::data_dir() / "bandai");
  REQUIRE(clips.size() > 700);
  const auto split = bandai_split(clips);
  CHECK(split == bandai_split(clips));

  std::map<std::string, Split> by_stem;
  for (size_t i = 0; i < clips.size(); ++i) by_stem[clips[i].stem] = split[i];
  auto reversed = clips;
  std::reverse(reversed.begin(), reversed.end());
  const auto rsplit = bandai_split(reversed);
  for (size_t i = 0; i < reversed.size(); ++i) CHECK(rsplit[i] == by_stem.at(reversed[i].stem));

  std::map<std::string, std::map<Split, int>> per_content;
  std::map<std::string, int> group_size;
  std::set<std::string> d2_pairs, d2_test_pairs;
  for (size_t i = 0; i < clips.size(); ++i) {
    const BandaiClip& c = clips[i];
    const std::string key = c.dataset + "_" + c.content;
    ++per_content[key][split[i]];
    ++group_size[key];
    if (c.dataset == "dataset-2") {
      d2_pairs.insert(c.content + "_" + c.style);
      if (split[i] == Split::test) {
        CHECK(c.take % 8 == 0);
        d2_test_pairs.insert(c.content + "_" + c.style);
      } else {
        CHECK(c.take % 8 != 0);
      }
    }
  }
  // Single-clip contents of dataset-1 (the shared copy lacks dance-long's BVH; a full download has it).
  const std::set<std::string> single_clip = {"dataset-1_kick", "dataset-1_respond", "dataset-1_dance-short", "dataset-1_dance-long"};
  int singletons = 0;
  for (const auto& [key, n] : group_size) {
    INFO(key);
    if (n < 2) {
      ++singletons;
      CHECK(single_clip.count(key) == 1);
      CHECK(per_content[key][Split::test] == 0);
      continue;
    }
    CHECK(per_content[key][Split::train] > 0);
    CHECK(per_content[key][Split::test] > 0);
    if (key.rfind("dataset-1_", 0) == 0) CHECK(per_content[key][Split::test] == 1);
  }
  CHECK(singletons >= 3);
  CHECK(d2_test_pairs == d2_pairs);  // every content x style of dataset-2 is tested
  CHECK(group_size.size() >= 16 + 10);

  // A group whose takes are all multiples of 8 keeps one clip for training.
  const std::vector<BandaiClip> eights = {parse_bandai_name("dataset-2_run_sad_008.bvh"), parse_bandai_name("dataset-2_run_happy_016.bvh")};
  const auto s8 = bandai_split(eights);
  CHECK(std::count(s8.begin(), s8.end(), Split::train) == 1);
  CHECK(bandai_subset(clips, Split::test).size() == static_cast<size_t>(std::count(split.begin(), split.end(), Split::test)));
  CHECK_THROWS_AS(bandai_split({eights[0], eights[0]}), fcm::ConfigError);
}

// ---------------------------------------------------------------------------------------------------
// Feature cache and the Bandai dataset

TEST_CASE("FeatureCache: hits, misses, and invalidation by source, preset, parameters and code version", "[data][cache]") {
  TempDir t;
  const fs::path src = t / "dataset-2_walk_normal_001.bvh";
  write_text(src, "HIERARCHY one");
  int calls = 0;
  // Each call returns different values, so a hit is recognisable: it returns the first call's values.
  const FeatureCache::Processor process = [&](const fs::path& p) {
    ++calls;
    Matrix<float> m(static_cast<Index>(fs::file_size(p)), 4);
    m.setConstant(static_cast<float>(calls));
    return m;
  };
  FeatureCacheConfig cfg{t / "cache", "smpl22", "fps=20", "features-1"};
  FeatureCache cache(cfg, process);

  const Matrix<float> first = cache.get(src);
  CHECK(calls == 1);
  CHECK(first.rows() == 13);
  CHECK(first(0, 0) == 1.0f);
  CHECK(cache.stats().misses == 1);
  const fs::path entry = cache.entry_path(src);
  CHECK(entry.parent_path() == t / "cache");
  CHECK_THAT(entry.filename().string(), Contains("dataset-2_walk_normal_001."));
  CHECK(fcm::load_npy_matrix<float>(entry).matrix == first);

  CHECK(cache.get(src) == first);
  CHECK(calls == 1);
  CHECK(cache.stats().hits == 1);
  // Persistent: a new cache object on the same directory hits.
  FeatureCache again(cfg, process);
  CHECK(again.get(src) == first);
  CHECK(calls == 1);

  const auto changed = [&](auto&& edit) {
    FeatureCacheConfig c = cfg;
    edit(c);
    FeatureCache other(c, process);
    const int before = calls;
    (void)other.get(src);
    return calls == before + 1;
  };
  CHECK(changed([](FeatureCacheConfig& c) { c.preset = "smpl22-yscaled"; }));
  CHECK(changed([](FeatureCacheConfig& c) { c.parameters = "fps=30"; }));
  CHECK(changed([](FeatureCacheConfig& c) { c.code_version = "features-2"; }));
  CHECK_FALSE(changed([](FeatureCacheConfig&) {}));  // the original entry is still there

  // Same size, one byte different: the content key changes.
  write_text(src, "HIERARCHY two");
  const Matrix<float> edited = cache.get(src);
  CHECK(edited(0, 0) == static_cast<float>(calls));
  CHECK(cache.stats().misses == 2);

  SECTION("size + mtime identity: a touch invalidates, nothing else is read") {
    FeatureCacheConfig c = cfg;
    c.identity = SourceIdentity::size_mtime;
    FeatureCache quick(c, process);
    (void)quick.get(src);
    const int before = calls;
    (void)quick.get(src);
    CHECK(calls == before);
    fs::last_write_time(src, fs::last_write_time(src) + std::chrono::seconds(10));
    (void)quick.get(src);
    CHECK(calls == before + 1);
  }
  SECTION("an unreadable entry is recomputed and replaced") {
    write_text(cache.entry_path(src), "not an npy file");
    const int before = calls;
    const Matrix<float> rebuilt = cache.get(src);
    CHECK(rebuilt(0, 0) == static_cast<float>(before + 1));
    CHECK(cache.stats().rebuilt == 1);
    CHECK(fcm::load_npy_matrix<float>(cache.entry_path(src)).matrix(0, 0) == static_cast<float>(before + 1));
  }
  SECTION("non-finite features are an error and are not stored") {
    FeatureCache bad({t / "cache2", "p", "q", "r"}, [](const fs::path&) {
      Matrix<float> m = Matrix<float>::Zero(3, 2);
      m(1, 1) = std::nanf("");
      return m;
    });
    CHECK_THAT(message_of<FormatError>([&] { (void)bad.get(src); }), Contains("row 1, column 1") && Contains(src.filename().string()));
    CHECK_FALSE(bad.contains(src));
  }
  SECTION("a missing source is an I/O error") {
    CHECK_THROWS_AS(cache.get(t / "missing.bvh"), fcm::IoError);
  }
}

TEST_CASE("BandaiDataset: features computed once per clip through the cache, captions drawn per sample, batches", "[data][bandai]") {
  TempDir t;
  std::vector<BandaiClip> clips;
  const char* names[] = {"dataset-2_wave-left-hand_elderly_001", "dataset-2_walk_youthful_002", "dataset-1_bow_chimpira_001",
                         "dataset-1_walk-back_old_001"};
  Index n = 50;
  for (const char* s : names) {
    write_text(t / (std::string(s) + ".bvh"), std::string(static_cast<size_t>(n), 'x'));
    n += 30;
  }
  write_text(t / "dataset-1_kick_normal_001.bvh", "tiny");
  write_text(t / "README.md", "not a clip");
  clips = list_bandai_clips(t.path);
  REQUIRE(clips.size() == 5);
  CHECK(clips[0].stem == "dataset-1_bow_chimpira_001");  // sorted by name

  int calls = 0;
  FeatureCache cache({t / "cache", "bandai", "fps=20", "v1"}, [&](const fs::path& p) {
    ++calls;
    return Matrix<float>::Constant(static_cast<Index>(fs::file_size(p)), 263, 0.5f);
  });
  BandaiDatasetConfig dcfg;
  dcfg.min_length = 40;
  BandaiDataset ds(clips, cache.as_processor(), dcfg);
  CHECK(calls == 5);  // once per clip, including the one dropped for its length
  CHECK(ds.size() == 4);
  CHECK(ds.dropped() == 1);
  CHECK(ds.dim() == 263);
  BandaiDataset again(clips, cache.as_processor(), dcfg);
  CHECK(calls == 5);  // all hits

  const CaptionGenerator gen(dcfg.caption_seed);
  for (size_t i = 0; i < ds.size(); ++i) {
    const BandaiClip& c = ds.clip(i);
    CHECK(ds.caption(i, 3).text == gen(c.stem, c.content, c.style, 3));
  }

  BatchConfig bcfg;
  bcfg.batch_size = 2;
  Batcher<BandaiDataset> batcher(ds, bcfg);
  size_t samples = 0;
  batcher.for_each_batch(0, [&](const Batch& b) {
    samples += b.ids.size();
    CHECK(b.motion.cols() == 263);
    for (size_t s = 0; s < b.ids.size(); ++s) {
      CHECK_FALSE(b.captions[s].empty());
      CHECK(b.tokens[s].empty());
    }
  });
  CHECK(samples == 4);

  std::vector<BandaiClip> unknown = {parse_bandai_name(t / "dataset-3_moonwalk_normal_001.bvh")};
  CHECK_THAT(message_of<fcm::ConfigError>([&] { BandaiDataset d(unknown, cache.as_processor()); }), Contains("moonwalk"));
}
