// The caption tagger (fcm/text/pos_tagger.hpp) and the HumanML3D-format writer (fcm/data/prepare.hpp): the
// tagger knows every word the Bandai caption generator produces, follows HumanML3D's process_text rules; the
// written folder reads back through HumanML3DDataset with the right counts, lengths, captions and tokens, the
// statistics have the right shape, the output is byte-identical across runs, and bad input names its file.
#include <fcm/data/captions.hpp>
#include <fcm/data/humanml3d.hpp>
#include <fcm/data/prepare.hpp>
#include <fcm/io/npy.hpp>
#include <fcm/text/pos_tagger.hpp>

#include "support/paths.hpp"

#include <catch2/catch.hpp>

#include "support/temp_dir.hpp"

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <string>
#include <vector>

namespace fs = std::filesystem;
using Catch::Matchers::Contains;
using fcm::Index;
using fcm::Matrix;
using namespace fcm::data;

namespace {

struct TempDir : fcm::test::TempDir {
  TempDir() : fcm::test::TempDir("fcm-prepare-test") {}
};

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

std::string tokens_of(std::string_view caption) {
  std::string s;
  for (const auto& [w, p] : fcm::text::humanml3d_tokens(caption)) s += (s.empty() ? "" : " ") + w + "/" + p;
  return s;
}

std::string bytes_of(const fs::path& p) { return fcm::read_file_bytes(p); }

// Every file under a folder with its bytes.
std::map<std::string, std::string> tree(const fs::path& root) {
  std::map<std::string, std::string> out;
  for (const auto& e : fs::recursive_directory_iterator(root))
    if (e.is_regular_file()) out[fs::relative(e.path(), root).string()] = bytes_of(e.path());
  return out;
}

const std::vector<std::string>& bow_clips() {
  static const std::vector<std::string> v = {"dataset-1_bow_active_001", "dataset-1_bow_angry_001", "dataset-1_bow_childish_001",
                                             "dataset-1_bow_feminine_001", "dataset-1_bow_happy_001"};
  return v;
}

fs::path bandai_bvh(const std::string& stem) { return fcm::test::data_dir() / "bandai" / "dataset-1" / "data" / (stem + ".bvh"); }

// Features computed once per clip for the whole file (the BVH pipeline is the slow part).
Matrix<float> cached_features(const fs::path& p) {
  static std::map<std::string, Matrix<float>> cache;
  auto it = cache.find(p.string());
  if (it == cache.end()) it = cache.emplace(p.string(), bvh_clip_features(p, fcm::motion::bandai_joint_map())).first;
  return it->second;
}

}  // namespace

TEST_CASE("the tagger follows HumanML3D's process_text rules", "[data][prepare]") {
  CHECK(tokens_of("A person walks forward, then turns left.") == "a/DET person/NOUN walk/VERB forward/ADV then/ADV turn/VERB left/ADV");
  CHECK(tokens_of("someone raises their right hand and waves") ==
        "someone/PRON raise/VERB their/DET right/ADJ hand/NOUN and/CCONJ wave/VERB");
  // '-' removed, "'s" and numbers dropped (not alphabetic), "is" not lemmatised (AUX), plurals lemmatised.
  CHECK(tokens_of("a man is running to get someone's attention 2 times") ==
        "a/DET man/NOUN is/AUX run/VERB to/PART get/VERB someone/PRON attention/NOUN time/NOUN");
  CHECK(tokens_of("says bye-bye with both hands") == "say/VERB byebye/INTJ with/ADP both/DET hand/NOUN");
  CHECK(tokens_of("walks to the left") == "walk/VERB to/ADP the/DET left/NOUN");
  CHECK(tokens_of("takes a walk and a few steps") == "take/VERB a/DET walk/NOUN and/CCONJ a/DET few/ADJ step/NOUN");
  // Unknown words: suffix rules, and the fallback is flagged.
  const auto t = fcm::text::tag_sentence("a person zigzags gleefully while juggling a blorp");
  std::map<std::string, std::pair<std::string, fcm::text::TagSource>> by;
  for (const auto& x : t) by[x.text] = {x.pos, x.source};
  CHECK(by["zigzags"].first == "VERB");
  CHECK(by["gleefully"].first == "ADV");
  CHECK(by["juggling"].first == "VERB");
  CHECK(by["blorp"].first == "NOUN");
  CHECK(by["blorp"].second == fcm::text::TagSource::fallback);
  CHECK(by["gleefully"].second == fcm::text::TagSource::rule);
  // Deterministic.
  CHECK(tokens_of("a tired person waves goodbye") == tokens_of("a tired person waves goodbye"));
}

TEST_CASE("the tagger's lexicon covers every word of the Bandai caption generator", "[data][prepare]") {
  std::set<std::string> unknown, captions;
  const CaptionGenerator gen(0);
  for (const auto& c : content_phrasings())
    for (const auto& s : style_phrasings())
      for (std::uint64_t v = 0; v < 48; ++v) {
        const std::string cap = gen("clip_" + c.label + "_" + s.label, c.label, s.label, v);
        if (!captions.insert(cap).second) continue;
        std::string no_dash;
        for (char ch : cap)
          if (ch != '-') no_dash.push_back(ch);
        for (const auto& tok : fcm::text::tag_sentence(no_dash))
          if (tok.alphabetic() && tok.source != fcm::text::TagSource::lexicon) unknown.insert(tok.text);
        const auto toks = fcm::text::humanml3d_tokens(cap);
        REQUIRE_FALSE(toks.empty());
        for (const auto& [w, p] : toks) CHECK_FALSE(p.empty());
      }
  INFO("captions enumerated: " << captions.size());
  CHECK(captions.size() > 5000);
  std::string list;
  for (const auto& w : unknown) list += w + " ";
  INFO("words outside the lexicon: " << list);
  CHECK(unknown.empty());
}

TEST_CASE("prepare writes a HumanML3D folder that reads back", "[data][prepare]") {
  TempDir tmp;
  std::vector<PrepareClip> clips;
  for (size_t i = 0; i < bow_clips().size(); ++i) {
    PrepareClip c{bow_clips()[i], bandai_bvh(bow_clips()[i]), {{"a person bows politely", 0, 0}, {"someone takes a bow", 0, 0}},
                  {i < 3 ? "train" : i == 3 ? "val" : "test"}};
    clips.push_back(std::move(c));
  }
  clips[0].captions.push_back({"the person bends forward", 0.5, 2.5});  // a segment: frames [10, 50)
  PrepareClip mirrored = clips[1];                                      // HumanML3D's mirrored ids are just ids
  mirrored.id = "M" + mirrored.id;
  clips.push_back(mirrored);
  PrepareClip none{"no_captions", bandai_bvh(bow_clips()[0]), {}, {"train"}};
  clips.push_back(none);

  PrepareConfig cfg;
  cfg.features = cached_features;
  const PrepareReport r = write_humanml3d_folder(clips, tmp.path, cfg);
  CHECK(r.written == 6);
  CHECK(r.no_captions == 1);
  CHECK(r.filtered_count() == 1);
  CHECK(r.split_sizes.at("train") == 4);
  CHECK(r.split_sizes.at("val") == 1);
  CHECK(r.split_sizes.at("test") == 1);

  for (const char* f : {"Mean.npy", "Std.npy", "train.txt", "val.txt", "test.txt", "all.txt"}) CHECK(fs::is_regular_file(tmp / f));
  CHECK(fcm::read_npy_header(tmp / "Mean.npy").shape == std::vector<Index>{263});
  CHECK(fcm::read_npy_header(tmp / "Std.npy").shape == std::vector<Index>{263});
  const auto stdv = fcm::load_npy_matrix<float>(tmp / "Std.npy").matrix;
  CHECK(stdv(0, 4) == stdv(0, 66));     // one value per feature group (ric positions)
  CHECK((stdv.array() >= 1e-3f).all());
  const Matrix<float> f0 = cached_features(bandai_bvh(bow_clips()[0]));
  const auto joints = fcm::read_npy_header(tmp / "new_joints" / (bow_clips()[0] + ".npy"));
  CHECK(joints.shape == std::vector<Index>{f0.rows(), 22, 3});

  const HumanML3DDataset train(tmp.path, "train");
  CHECK(train.file_count() == 4);
  CHECK(train.size() == 5);  // 4 whole clips + 1 segment
  std::map<std::string, const MotionEntry*> by_id;
  for (const auto& e : train.entries()) by_id[e.id] = &e;
  REQUIRE(by_id.count(bow_clips()[0]));
  CHECK(by_id[bow_clips()[0]]->length() == f0.rows());
  CHECK(by_id[bow_clips()[0]]->captions.size() == 2);
  CHECK(by_id[bow_clips()[0]]->captions[0].text == "a person bows politely");
  CHECK(by_id[bow_clips()[0]]->captions[0].tokens ==
        std::vector<Token>{{"a", "DET"}, {"person", "NOUN"}, {"bow", "VERB"}, {"politely", "ADV"}});
  REQUIRE(by_id.count(bow_clips()[0] + "#3"));
  CHECK(by_id[bow_clips()[0] + "#3"]->begin == 10);
  CHECK(by_id[bow_clips()[0] + "#3"]->end == 50);
  CHECK(by_id.count("M" + bow_clips()[1]) == 1);
  for (size_t i = 0; i < train.size(); ++i)
    if (train.entry(i).file_id == bow_clips()[0])
      CHECK(train.motion(i) == f0.middleRows(train.entry(i).begin, train.entry(i).length()));
  CHECK(HumanML3DDataset(tmp.path, "test").size() == 1);
  CHECK(read_split_file(tmp / "all.txt").size() == 6);
  CHECK(is_humanml3d_root(tmp.path));

  // The same input gives the same bytes.
  TempDir again;
  write_humanml3d_folder(clips, again.path, cfg);
  CHECK(tree(tmp.path) == tree(again.path));

  // Filters: a higher minimum length drops clips and says so.
  TempDir strict;
  PrepareConfig sc = cfg;
  Index shortest = f0.rows(), longest = 0;
  for (const auto& c : clips) {
    if (c.splits != std::vector<std::string>{"train"}) continue;
    shortest = std::min(shortest, cached_features(c.bvh).rows());
    longest = std::max(longest, cached_features(c.bvh).rows());
  }
  REQUIRE(shortest < longest);
  sc.min_frames = shortest + 1;
  const PrepareReport rs = write_humanml3d_folder(clips, strict.path, sc);
  CHECK(rs.too_short >= 1);
  CHECK(rs.written + rs.filtered_count() == clips.size());
}

TEST_CASE("the Bandai preset and the generic preset", "[data][prepare]") {
  const fs::path root = fcm::test::data_dir() / "bandai";
  const auto b = bandai_prepare_clips(root, 3, 4);
  REQUIRE(b.size() == 4);
  for (const auto& c : b) {
    CHECK_FALSE(c.captions.empty());
    CHECK(c.captions.size() <= 3);
    CHECK_FALSE(c.splits.empty());
  }

  TempDir src;
  for (const auto& s : bow_clips()) fs::create_symlink(bandai_bvh(s), src / (s + ".bvh"));
  const auto write_json = [&](const std::string& text) {
    std::ofstream(src / "captions.json") << text;
    return src / "captions.json";
  };
  const fs::path js = write_json(R"({
    "dataset-1_bow_active_001": ["a person bows", {"text": "someone bends forward", "start": 0.5, "end": 2.0}],
    "dataset-1_bow_angry_001": {"captions": ["an angry bow"], "split": "train"},
    "dataset-1_bow_childish_001": {"captions": ["a childish bow"], "split": "test"}
  })");
  const auto g = generic_prepare_clips(src.path, js);
  REQUIRE(g.size() == 5);
  CHECK(g[0].captions.size() == 2);
  CHECK(g[0].captions[1].start == 0.5);
  CHECK(g[1].splits == std::vector<std::string>{"train"});
  CHECK(g[2].splits == std::vector<std::string>{"test"});
  CHECK(g[3].captions.empty());  // no entry: filtered by the writer

  // Errors name the file and the field.
  CHECK_THAT(message_of<fcm::FormatError>([&] { generic_prepare_clips(src.path, write_json("{\n \"x\": [\n")); }),
             Contains("captions.json") && Contains("line"));
  CHECK_THAT(message_of<fcm::FormatError>([&] { generic_prepare_clips(src.path, write_json(R"({"nothere": ["a"]})")); }),
             Contains("nothere") && Contains("no BVH file"));
  CHECK_THAT(message_of<fcm::FormatError>(
                 [&] { generic_prepare_clips(src.path, write_json(R"({"dataset-1_bow_active_001": [{"text": "a", "start": "x"}]})")); }),
             Contains("caption 1") && Contains("'start'"));
  CHECK_THAT(message_of<fcm::FormatError>(
                 [&] { generic_prepare_clips(src.path, write_json(R"({"dataset-1_bow_active_001": {"captions": [], "split": "dev"}})")); }),
             Contains("'split'") && Contains("dev"));
  TempDir out;
  std::vector<PrepareClip> bad = {{"c1", bandai_bvh(bow_clips()[0]), {{"a # b", 0, 0}}, {"train"}}};
  CHECK_THAT(message_of<fcm::FormatError>([&] { write_humanml3d_folder(bad, out.path); }), Contains("clip 'c1' caption 1") && Contains("'#'"));
  bad[0].captions = {{"a person bows", 2.0, 1.0}};
  CHECK_THAT(message_of<fcm::FormatError>([&] { write_humanml3d_folder(bad, out.path); }), Contains("end") && Contains("after start"));
}
