// Natural-language captions for label-only motion corpora (the Bandai-Namco datasets), from content and
// style labels.
//
// A Bandai clip carries two labels, a content ("wave-right-hand", "walk-turn-left") and a style ("tired",
// "old", "chimpira"). A text-to-motion model needs sentences, and one fixed sentence per label pair would
// teach it a lookup table, so each caption is composed from several independent choices:
//   subject     "a person", "someone", ... or a styled subject ("an old man", "a tired person")
//   action      several verb phrases per content ("waves {hand}", "raises {hand} and waves", ...)
//   side        for contents with a side: "{poss} right hand", "the right hand", "both arms", ...
//   style       an adverb ("tiredly"), before or after the action, or a manner phrase after a comma
//               (", like an old man"), or the styled subject; "normal" mostly adds nothing
// e.g. "a person waves their right hand tiredly", "someone walks forward, then turns left, like an old
// man", "an exhausted person raises both arms".
//
// Determinism: the caption of (clip, variant) is drawn from an fcm::Rng seeded by
// seed_of(generator seed, fnv1a(clip key), variant), so it is the same on every platform and run, and
// does not depend on which other clips exist.
//
// The label tables below cover every content and style label of Bandai-Namco-Research-Motiondataset-1
// and -2 (file names, cfg/*.txt and READMEs, including the README spelling "children" of the file label
// "childish" and "raise-up-left-hand", which README-2 misprints). Phrasings were chosen after looking at
// the motions: "walk-left"/"walk-right" (dataset-1) walk towards that side facing it, not sidestepping;
// "bye" waves one hand, "byebye" both; "respond" raises one arm. Captions are lower case, without a final
// period, like most HumanML3D captions.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/data/hash.hpp"

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI::data {

enum class Side { none, left, right, both };

// Verb phrases in the third person singular. Placeholders: {hand} (a side's hand phrase, below), {dir}
// ("left"/"right"), {poss} (the subject's possessive: "their", "his", "her").
struct ContentPhrasing {
  std::string label;
  Side side = Side::none;
  std::vector<std::string> actions;
};

struct Subject {
  std::string noun;  // "a person", "an old man"
  std::string poss;  // "their", "his"
};

struct StylePhrasing {
  std::string label;
  std::vector<std::string> adverbs;  // "tiredly": after the action, or first followed by a comma
  std::vector<std::string> manners;  // "like an old man": after the action and a comma
  std::vector<Subject> subjects;     // styled subjects replacing the generic one
  bool neutral = false;              // "normal": the plain caption is the most common form
};

// How the style enters the sentence.
enum class CaptionForm { plain, adverb_after, adverb_before, manner, styled_subject };

struct CaptionParts {
  std::string text;
  CaptionForm form = CaptionForm::plain;
  std::size_t action = 0;    // index into ContentPhrasing::actions
  std::string subject;       // the subject noun used
  std::string style_phrase;  // the adverb / manner phrase / styled subject; empty for a plain caption
};

inline const std::vector<Subject>& generic_subjects() {
  static const std::vector<Subject> s = {
      {"a person", "their"}, {"someone", "their"}, {"the person", "their"}, {"a figure", "their"}, {"a character", "their"}};
  return s;
}

// What {hand} becomes for each side.
inline const std::vector<std::string>& hand_phrases(Side side) {
  static const std::vector<std::string> none;
  static const std::vector<std::string> left = {"{poss} left hand", "{poss} left arm", "the left hand"};
  static const std::vector<std::string> right = {"{poss} right hand", "{poss} right arm", "the right hand"};
  static const std::vector<std::string> both = {"both hands", "both of {poss} hands", "both arms"};
  switch (side) {
    case Side::left: return left;
    case Side::right: return right;
    case Side::both: return both;
    default: return none;
  }
}

inline const std::vector<ContentPhrasing>& content_phrasings() {
  static const std::vector<ContentPhrasing> t = {
      // locomotion (both datasets)
      {"walk", Side::none, {"walks forward", "walks straight ahead", "walks ahead in a straight line", "takes a walk forward"}},
      {"run", Side::none, {"runs forward", "runs straight ahead", "runs ahead in a straight line", "is running forward"}},
      // dataset-1
      {"dash", Side::none, {"dashes forward", "sprints forward", "runs forward at full speed", "breaks into a sprint"}},
      {"walk-back", Side::none, {"walks backward", "walks backwards a few steps", "steps backward", "moves back, walking backwards"}},
      {"walk-left", Side::left, {"walks to the {dir}", "walks toward the {dir}", "walks off to the {dir}", "walks to {poss} {dir}"}},
      {"walk-right", Side::right, {"walks to the {dir}", "walks toward the {dir}", "walks off to the {dir}", "walks to {poss} {dir}"}},
      {"bow", Side::none, {"bows", "takes a bow", "bows forward", "bends forward in a bow"}},
      {"bye", Side::none, {"waves goodbye", "waves a hand to say goodbye", "says goodbye with a wave", "waves bye with one hand"}},
      {"byebye", Side::none, {"waves goodbye with both hands", "waves both hands to say bye-bye", "says bye-bye, waving both hands",
                              "waves both arms in farewell"}},
      {"guide", Side::none, {"gestures to show someone the way", "points the way with a hand", "guides someone with a sweep of the arm",
                             "shows someone where to go with a hand gesture"}},
      {"respond", Side::none, {"raises a hand in response", "responds to someone by raising a hand", "answers a call, lifting a hand",
                               "lifts a hand to reply"}},
      {"call", Side::none, {"calls out to someone", "calls to someone in the distance", "shouts to call someone over",
                            "calls out to get someone's attention"}},
      {"punch", Side::none, {"throws a punch", "punches forward", "punches the air", "throws a few punches"}},
      {"kick", Side::none, {"kicks", "kicks forward", "throws a kick", "kicks out with one leg"}},
      {"slash", Side::none, {"slashes with a sword", "swings a sword in a slashing motion", "makes a slashing attack",
                             "slashes forward as if holding a blade"}},
      {"dance-long", Side::none, {"performs a long dance", "dances a long routine", "does a long dance routine", "dances for a long while"}},
      {"dance-short", Side::none, {"performs a short dance", "dances a short routine", "does a short dance routine", "dances briefly"}},
      // dataset-2
      {"walk-turn-left", Side::left, {"walks forward, then turns {dir}", "walks and turns to the {dir}", "walks, making a {dir} turn",
                                      "walks ahead and turns {dir}", "takes a few steps and turns {dir}"}},
      {"walk-turn-right", Side::right, {"walks forward, then turns {dir}", "walks and turns to the {dir}", "walks, making a {dir} turn",
                                        "walks ahead and turns {dir}", "takes a few steps and turns {dir}"}},
      {"wave-left-hand", Side::left, {"waves {hand}", "waves {hand} in the air", "raises {hand} and waves", "greets someone by waving {hand}",
                                      "waves hello with {hand}"}},
      {"wave-right-hand", Side::right, {"waves {hand}", "waves {hand} in the air", "raises {hand} and waves", "greets someone by waving {hand}",
                                        "waves hello with {hand}"}},
      {"wave-both-hands", Side::both, {"waves {hand}", "waves {hand} in the air", "raises {hand} and waves", "greets someone by waving {hand}",
                                       "waves hello with {hand}"}},
      {"raise-up-left-hand", Side::left, {"raises {hand}", "lifts {hand} up", "puts {hand} up in the air", "raises {hand} above {poss} head",
                                          "holds {hand} up high"}},
      {"raise-up-right-hand", Side::right, {"raises {hand}", "lifts {hand} up", "puts {hand} up in the air", "raises {hand} above {poss} head",
                                            "holds {hand} up high"}},
      {"raise-up-both-hands", Side::both, {"raises {hand}", "lifts {hand} up", "puts {hand} up in the air", "raises {hand} above {poss} head",
                                           "holds {hand} up high"}},
  };
  return t;
}

inline const std::vector<StylePhrasing>& style_phrasings() {
  static const std::vector<StylePhrasing> t = [] {
    const auto old_subjects = std::vector<Subject>{{"an old man", "his"}, {"an elderly person", "their"}, {"an old woman", "her"}};
    const auto tired_subjects = std::vector<Subject>{{"a tired person", "their"}, {"an exhausted person", "their"}, {"a weary person", "their"}};
    const auto child_subjects = std::vector<Subject>{{"a child", "their"}, {"a little kid", "their"}, {"a young child", "their"}};
    const auto macho_subjects = std::vector<Subject>{{"a macho man", "his"}, {"a tough guy", "his"}, {"a manly man", "his"}};
    const auto active_subjects = std::vector<Subject>{{"an energetic person", "their"}, {"a lively person", "their"}};
    return std::vector<StylePhrasing>{
        {"normal", {"normally", "casually", "naturally"}, {"in a normal way", "in an ordinary manner", "in a relaxed, natural way"}, {}, true},
        {"happy", {"happily", "cheerfully", "joyfully"}, {"in a happy mood", "with a cheerful air", "looking happy"},
         {{"a happy person", "their"}, {"a cheerful person", "their"}}},
        {"sad", {"sadly", "gloomily", "sorrowfully"}, {"in a sad mood", "looking dejected", "as if feeling down"},
         {{"a sad person", "their"}, {"a dejected person", "their"}}},
        {"angry", {"angrily", "furiously", "irritably"}, {"in an angry way", "as if furious", "looking annoyed"},
         {{"an angry person", "their"}, {"a furious person", "their"}}},
        {"proud", {"proudly", "haughtily", "with pride"}, {"with great pride", "with chest puffed out", "in a proud, haughty manner"},
         {{"a proud person", "their"}, {"a haughty person", "their"}}},
        {"not-confident", {"timidly", "hesitantly", "nervously"}, {"without confidence", "as if unsure of themselves", "in a shy, hesitant way"},
         {{"a timid person", "their"}, {"an insecure person", "their"}}},
        {"masculinity", {"manfully", "boldly", "in a macho way"}, {"in a masculine way", "like a macho man", "with a manly swagger"}, macho_subjects},
        {"masculine", {"manfully", "boldly", "in a macho way"}, {"in a masculine way", "like a macho man", "with a manly swagger"}, macho_subjects},
        {"feminine", {"gracefully", "daintily", "elegantly"}, {"in a feminine way", "in a ladylike manner", "with feminine grace"},
         {{"a graceful woman", "her"}, {"an elegant lady", "her"}}},
        {"childish", {"childishly", "playfully", "impishly"}, {"like a child", "like a little kid", "in a childish way"}, child_subjects},
        {"children", {"childishly", "playfully", "impishly"}, {"like a child", "like a little kid", "in a childish way"}, child_subjects},
        {"old", {"feebly", "stiffly", "slowly and carefully"}, {"like an old man", "like an elderly person", "as an old person would"}, old_subjects},
        {"elderly", {"feebly", "stiffly", "slowly and carefully"}, {"like an old man", "like an elderly person", "as an old person would"},
         old_subjects},
        {"tired", {"tiredly", "wearily", "sluggishly"}, {"as if exhausted", "looking worn out", "like someone who is very tired"}, tired_subjects},
        {"exhausted", {"tiredly", "wearily", "sluggishly"}, {"as if exhausted", "looking worn out", "like someone who is very tired"},
         tired_subjects},
        {"active", {"energetically", "actively", "vigorously"}, {"with lots of energy", "in a lively way", "full of energy"}, active_subjects},
        {"musical", {"theatrically", "rhythmically", "showily"}, {"like a musical performer", "as if on stage in a musical", "with theatrical flair"},
         {{"a musical actor", "their"}, {"a stage performer", "their"}}},
        {"giant", {"heavily", "ponderously", "lumberingly"}, {"like a giant", "like a huge, heavy giant", "as if they were a giant"},
         {{"a giant", "their"}, {"a huge giant", "their"}}},
        // chimpira (Japanese): a small-time thug or street punk
        {"chimpira", {"thuggishly", "insolently", "cockily"}, {"like a street punk", "like a small-time thug", "with a punk's swagger"},
         {{"a street punk", "their"}, {"a young thug", "his"}, {"a delinquent", "their"}}},
        {"youthful", {"youthfully", "briskly", "sprightly"}, {"like a young person", "with youthful energy", "in a youthful way"},
         {{"a young person", "their"}, {"a teenager", "their"}}},
    };
  }();
  return t;
}

inline const ContentPhrasing* find_content_phrasing(std::string_view label) {
  for (const auto& c : content_phrasings())
    if (c.label == label) return &c;
  return nullptr;
}

inline const StylePhrasing* find_style_phrasing(std::string_view label) {
  for (const auto& s : style_phrasings())
    if (s.label == label) return &s;
  return nullptr;
}

namespace detail {

inline void replace_all(std::string& s, std::string_view from, std::string_view to) {
  for (std::size_t pos = s.find(from); pos != std::string::npos; pos = s.find(from, pos + to.size())) s.replace(pos, from.size(), to);
}

template <class V>
const typename V::value_type& pick(const V& v, Rng& rng) {
  return v[static_cast<std::size_t>(rng.below(v.size()))];
}

}  // namespace detail

// One caption from the rng's next draws. Throws ConfigError for a label without phrasing.
inline CaptionParts compose_caption(std::string_view content, std::string_view style, Rng& rng) {
  const ContentPhrasing* c = find_content_phrasing(content);
  if (!c) throw ConfigError("captions: no phrasing for content label '" + std::string(content) + "'");
  const StylePhrasing* s = find_style_phrasing(style);
  if (!s) throw ConfigError("captions: no phrasing for style label '" + std::string(style) + "'");

  // Neutral styles are mostly plain; the others always say their style, in one of four ways.
  static constexpr CaptionForm neutral_forms[] = {CaptionForm::plain, CaptionForm::plain, CaptionForm::plain,
                                                  CaptionForm::adverb_after, CaptionForm::manner};
  static constexpr CaptionForm styled_forms[] = {CaptionForm::adverb_after, CaptionForm::adverb_before, CaptionForm::manner,
                                                 CaptionForm::styled_subject};
  CaptionParts out;
  out.form = s->neutral ? neutral_forms[rng.below(std::size(neutral_forms))] : styled_forms[rng.below(std::size(styled_forms))];
  if (out.form == CaptionForm::styled_subject && s->subjects.empty()) out.form = CaptionForm::manner;
  if (out.form == CaptionForm::manner && s->manners.empty()) out.form = CaptionForm::adverb_after;
  if ((out.form == CaptionForm::adverb_after || out.form == CaptionForm::adverb_before) && s->adverbs.empty()) out.form = CaptionForm::plain;

  const Subject& subj = out.form == CaptionForm::styled_subject ? detail::pick(s->subjects, rng) : detail::pick(generic_subjects(), rng);
  out.subject = subj.noun;
  out.action = static_cast<std::size_t>(rng.below(c->actions.size()));
  std::string action = c->actions[out.action];
  if (action.find("{hand}") != std::string::npos) detail::replace_all(action, "{hand}", detail::pick(hand_phrases(c->side), rng));
  detail::replace_all(action, "{dir}", c->side == Side::left ? "left" : "right");
  detail::replace_all(action, "{poss}", subj.poss);

  const std::string clause = subj.noun + " " + action;
  switch (out.form) {
    case CaptionForm::plain: out.text = clause; break;
    case CaptionForm::adverb_after:
      out.style_phrase = detail::pick(s->adverbs, rng);
      out.text = clause + " " + out.style_phrase;
      break;
    case CaptionForm::adverb_before:
      out.style_phrase = detail::pick(s->adverbs, rng);
      out.text = out.style_phrase + ", " + clause;
      break;
    case CaptionForm::manner:
      out.style_phrase = detail::pick(s->manners, rng);
      out.text = clause + ", " + out.style_phrase;
      break;
    case CaptionForm::styled_subject:
      out.style_phrase = subj.noun;
      out.text = clause;
      break;
  }
  return out;
}

// Captions keyed by (clip, variant): the same arguments give the same caption everywhere.
class CaptionGenerator {
 public:
  explicit CaptionGenerator(std::uint64_t seed = 0) : seed_(seed) {}

  // clip_key identifies the clip (the file stem, e.g. "dataset-2_walk_normal_001").
  CaptionParts parts(std::string_view clip_key, std::string_view content, std::string_view style, std::uint64_t variant) const {
    Rng rng(seed_of(seed_, fnv1a(clip_key), variant));
    return compose_caption(content, style, rng);
  }
  std::string operator()(std::string_view clip_key, std::string_view content, std::string_view style, std::uint64_t variant) const {
    return parts(clip_key, content, style, variant).text;
  }
  std::uint64_t seed() const { return seed_; }

 private:
  std::uint64_t seed_;
};

}  // namespace fcm::data
