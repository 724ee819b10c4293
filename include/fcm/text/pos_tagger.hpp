// A small deterministic part-of-speech tagger and lemmatiser for motion captions, producing the tokens of
// HumanML3D's texts/<id>.txt files ("a/DET person/NOUN walk/VERB forward/ADV").
//
// What HumanML3D does (its text_process.py, process_text): remove every '-' from the caption, run spaCy's
// en_core_web_sm, keep only alphabetic tokens (punctuation, numbers written as digits and clitics such as
// "'s" / "n't" disappear), write NOUN and VERB tokens as their lemma, except the word "left" (spaCy would
// lemmatise "left" to "leave"), every other token as it is, each as word/UPOS. humanml3d_tokens() follows
// those rules, and lower-cases the words.
//
// What this is NOT: spaCy. There is no statistical model here, only
//   * a lexicon (lexicon() below) of Universal POS candidates and lemmas for every word the Bandai caption
//     generator (fcm/data/captions.hpp) can produce and a few hundred common motion-description words;
//   * context rules choosing among a word's candidates from its neighbours (NOUN after a determiner or an
//     adjective, VERB after a subject or "to", "left"/"right" ADJ before a noun, NOUN after a determiner at the
//     end of a phrase, ADV after a verb; "to" PART before a verb and ADP otherwise; ...);
//   * suffix rules for words the lexicon does not know: -ly ADV, -ing VERB (ADJ between a determiner and a
//     noun), -ed VERB (ADJ after a determiner or "be"), -s a plural NOUN after a determiner / adjective /
//     preposition and a 3rd-person VERB after a subject, -ful/-ous/-ive/-able/-al/-ish/-less ADJ; anything else
//     is a NOUN (TagSource::fallback), as spaCy mostly does with unknown words;
//   * rule-based lemmas (the lexicon's, then -ies -> y, -es / -s, -ing / -ed with consonant undoubling and a
//     few e-restoring patterns, and a table of irregular forms).
// Where it can differ from spaCy: ambiguous words in unusual constructions (noun-verb homographs such as
// "walk", "turn", "wave" are decided by the word before them, so "a hand gesture" is NOUN NOUN but an odd
// word order may tag a noun as a verb); adverb/adposition particles ("up", "out", "over") are ADP only before
// a noun phrase; possessives are DET (as spaCy 2.x, which HumanML3D used, tagged "his"); proper nouns are
// never PROPN; the lemmas of unknown words are heuristic ("loving" -> "love" but "hoping" -> "hop").
// Everything is a pure function of the sentence: the same text gives the same tokens on every platform.
#pragma once

#include "fcm/core/abi.hpp"

#include <algorithm>
#include <cstddef>
#include <map>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::text {

// Where a token's tag came from.
enum class TagSource { lexicon, rule, fallback };

struct PosToken {
  std::string text;   // as tokenised, lower case ("walks", "'s", ",")
  std::string lemma;  // "walk"
  std::string pos;    // Universal POS: VERB, NOUN, DET, ADP, NUM, AUX, PRON, ADJ, ADV, PART, CCONJ, SCONJ, INTJ, PUNCT, SYM, X
  TagSource source = TagSource::lexicon;
  bool alphabetic() const {
    return !text.empty() && std::all_of(text.begin(), text.end(), [](char c) { return c >= 'a' && c <= 'z'; });
  }
};

namespace pos_detail {

struct Entry {
  std::vector<std::string> pos;  // candidates, the first is the default
  std::string lemma;             // empty: the word itself
};

// "word POS[|POS...] [lemma]" per line. Verbs are listed with their inflections so that the lemma is exact.
inline constexpr const char* kLexicon = R"(a DET
an DET
the DET
this DET
that DET|SCONJ|PRON
these DET
those DET
some DET
each DET
every DET
another DET
all DET
no DET
any DET
both DET|PRON
either DET
his DET
her DET
their DET
its DET
my DET
your DET
our DET
he PRON
she PRON
they PRON
it PRON
i PRON
you PRON
we PRON
him PRON
them PRON
me PRON
us PRON
someone PRON
somebody PRON
something PRON
anyone PRON
everyone PRON
nothing PRON
himself PRON
herself PRON
themselves PRON
itself PRON
myself PRON
who PRON
what PRON
which DET|PRON
one NUM
two NUM
three NUM
four NUM
five NUM
six NUM
seven NUM
eight NUM
nine NUM
ten NUM
twenty NUM
hundred NUM
first ADJ
second ADJ|NOUN
third ADJ
last ADJ
next ADJ
once ADV
twice ADV
is AUX be
are AUX be
was AUX be
were AUX be
be AUX
been AUX be
being AUX be
am AUX be
would AUX
will AUX
can AUX
could AUX
should AUX
may AUX
might AUX
must AUX
does VERB|AUX do
do VERB|AUX
did VERB|AUX do
doing VERB do
done VERB do
has VERB|AUX have
have VERB|AUX
had VERB|AUX have
having VERB have
not PART
to ADP|PART
and CCONJ
or CCONJ
but CCONJ
nor CCONJ
then ADV
as SCONJ|ADP
if SCONJ
while SCONJ|NOUN
because SCONJ
until SCONJ|ADP
before ADP|SCONJ|ADV
after ADP|SCONJ|ADV
where ADV
when ADV
how ADV
of ADP
in ADP
on ADP
at ADP
with ADP
without ADP
by ADP
for ADP
from ADP
into ADP
onto ADP
toward ADP
towards ADP
through ADP
across ADP
along ADP
against ADP
between ADP
behind ADP|ADV
beside ADP
near ADP
under ADP
below ADP
above ADP
like ADP|VERB
than ADP
about ADP|ADV
around ADP|ADV
up ADP|ADV
down ADP|ADV
out ADP|ADV
off ADP|ADV
over ADP|ADV
back ADV|NOUN
away ADV
forward ADV
forwards ADV
backward ADV
backwards ADV
sideways ADV
ahead ADV
again ADV
here ADV
there ADV
very ADV
too ADV
also ADV
slightly ADV
quickly ADV
slowly ADV
together ADV
apart ADV
still ADV
just ADV
almost ADV
clockwise ADV
counterclockwise ADV
anticlockwise ADV
high ADV|ADJ
low ADV|ADJ
straight ADV|ADJ
left ADJ|NOUN|ADV
right ADJ|NOUN|ADV
hello INTJ
bye INTJ
byebye INTJ
hi INTJ
goodbye NOUN
farewell NOUN
person NOUN
people NOUN
man NOUN
men NOUN man
woman NOUN
women NOUN woman
figure NOUN
character NOUN
child NOUN
children NOUN child
kid NOUN
guy NOUN
lady NOUN
teenager NOUN
giant NOUN|ADJ
actor NOUN
performer NOUN
punk NOUN
thug NOUN
delinquent NOUN
street NOUN
stage NOUN
hand NOUN|VERB
hands NOUN|VERB hand
arm NOUN
arms NOUN arm
leg NOUN
legs NOUN leg
foot NOUN
feet NOUN foot
knee NOUN
knees NOUN knee
head NOUN|VERB
shoulder NOUN
shoulders NOUN shoulder
hip NOUN
hips NOUN hip
body NOUN
torso NOUN
waist NOUN
chest NOUN
finger NOUN
fingers NOUN finger
elbow NOUN
elbows NOUN elbow
wrist NOUN
ankle NOUN
toe NOUN
toes NOUN toe
side NOUN
sides NOUN side
air NOUN
way NOUN
line NOUN
direction NOUN
circle NOUN|VERB
circles NOUN|VERB circle
place NOUN
position NOUN
ground NOUN
floor NOUN
ball NOUN
chair NOUN
object NOUN
time NOUN
times NOUN time
distance NOUN
attention NOUN
response NOUN
blade NOUN
sword NOUN
routine NOUN
motion NOUN
movement NOUN
mood NOUN
manner NOUN
pride NOUN
confidence NOUN
swagger NOUN
grace NOUN
flair NOUN
energy NOUN
lots NOUN lot
lot NOUN
speed NOUN
sprint NOUN|VERB
sprints VERB|NOUN sprint
line NOUN
gesture NOUN|VERB
gestures VERB|NOUN gesture
sweep NOUN|VERB
attack NOUN|VERB
punch NOUN|VERB
punches VERB|NOUN punch
kick NOUN|VERB
kicks VERB|NOUN kick
bow NOUN|VERB
bows VERB|NOUN bow
dance NOUN|VERB
dances VERB|NOUN dance
wave NOUN|VERB
waves VERB|NOUN wave
walk NOUN|VERB
walks VERB|NOUN walk
run NOUN|VERB
runs VERB|NOUN run
step NOUN|VERB
steps NOUN|VERB step
turn NOUN|VERB
turns VERB|NOUN turn
call NOUN|VERB
calls VERB|NOUN call
reply NOUN|VERB
jump NOUN|VERB
jumps VERB|NOUN jump
answers VERB|NOUN answer
points VERB|NOUN point
shows VERB|NOUN show
show VERB|NOUN
guides VERB|NOUN guide
swings VERB|NOUN swing
breaks VERB|NOUN break
holds VERB|NOUN hold
moves VERB|NOUN move
raises VERB|NOUN raise
lifts VERB|NOUN lift
puts VERB put
takes VERB take
makes VERB make
throws VERB|NOUN throw
shouts VERB|NOUN shout
greets VERB greet
says VERB say
responds VERB respond
performs VERB perform
bends VERB bend
dashes VERB|NOUN dash
slashes VERB|NOUN slash
walking VERB walk
running VERB run
waving VERB wave
raising VERB raise
lifting VERB lift
holding VERB hold
making VERB make
looking VERB look
feeling VERB feel
slashing VERB|ADJ slash
worn VERB wear
puffed VERB puff
say VERB
go VERB
get VERB
raise VERB
lift VERB
hold VERB
walked VERB walk
ran VERB run
went VERB go
took VERB take
threw VERB throw
stood VERB stand
sat VERB sit
fell VERB fall
got VERB get
came VERB come
made VERB make
held VERB hold
bent VERB bend
put VERB
spun VERB spin
swung VERB swing
kept VERB keep
brought VERB bring
began VERB begin
jumped VERB jump
kicked VERB kick
turned VERB turn
stands VERB stand
stand VERB
sits VERB sit
sit VERB
squats VERB squat
squat VERB|NOUN
crouches VERB crouch
crouch VERB
kneels VERB kneel
kneel VERB
leans VERB lean
lean VERB
stretches VERB|NOUN stretch
stretch VERB|NOUN
spins VERB spin
spin VERB|NOUN
rotates VERB rotate
rotate VERB
twists VERB twist
twist VERB|NOUN
catches VERB catch
catch VERB
picks VERB pick
pick VERB
climbs VERB climb
climb VERB
crawls VERB crawl
crawl VERB
stomps VERB stomp
jogs VERB jog
jog VERB|NOUN
jogging VERB jog
marches VERB march
march VERB
stumbles VERB stumble
falls VERB fall
fall VERB|NOUN
balances VERB balance
balance NOUN|VERB
claps VERB clap
clap VERB
reaches VERB reach
reach VERB
grabs VERB grab
grab VERB
pushes VERB push
push VERB
pulls VERB pull
pull VERB
shakes VERB shake
shake VERB
nods VERB nod
nod VERB
hops VERB hop
hop VERB
skips VERB skip
skip VERB
starts VERB start
start VERB
stops VERB stop
stop VERB
begins VERB begin
goes VERB go
comes VERB come
come VERB
keeps VERB keep
looks VERB look
look VERB
uses VERB use
use VERB
seems VERB seem
appears VERB appear
tries VERB try
wants VERB want
plays VERB play
play VERB
swims VERB swim
paces VERB pace
lunges VERB lunge
salutes VERB salute
returns VERB return
repeats VERB repeat
happy ADJ
sad ADJ
angry ADJ
proud ADJ
tired ADJ
old ADJ
young ADJ
little ADJ
small ADJ
big ADJ
large ADJ
long ADJ
short ADJ
full ADJ
great ADJ
huge ADJ
heavy ADJ
tough ADJ
macho ADJ
manly ADJ
lively ADJ
elderly ADJ
energetic ADJ
cheerful ADJ
dejected ADJ
furious ADJ
annoyed ADJ
haughty ADJ
timid ADJ
insecure ADJ
unsure ADJ
shy ADJ
hesitant ADJ
masculine ADJ
feminine ADJ
ladylike ADJ
graceful ADJ
elegant ADJ
childish ADJ
exhausted ADJ
weary ADJ
musical ADJ|NOUN
theatrical ADJ
youthful ADJ
smalltime ADJ
normal ADJ
ordinary ADJ
relaxed ADJ
natural ADJ
few ADJ
several ADJ
same ADJ
other ADJ
slow ADJ
fast ADJ|ADV
quick ADJ
front NOUN|ADJ
sprightly ADV|ADJ
actively ADV
angrily ADV
boldly ADV
briefly ADV
briskly ADV
carefully ADV
casually ADV
cheerfully ADV
childishly ADV
cockily ADV
daintily ADV
elegantly ADV
energetically ADV
feebly ADV
furiously ADV
gloomily ADV
gracefully ADV
happily ADV
haughtily ADV
heavily ADV
hesitantly ADV
impishly ADV
insolently ADV
irritably ADV
joyfully ADV
lumberingly ADV
manfully ADV
naturally ADV
nervously ADV
normally ADV
playfully ADV
ponderously ADV
proudly ADV
rhythmically ADV
sadly ADV
showily ADV
sluggishly ADV
sorrowfully ADV
stiffly ADV
theatrically ADV
thuggishly ADV
timidly ADV
tiredly ADV
vigorously ADV
wearily ADV
youthfully ADV
gently ADV
smoothly ADV
suddenly ADV
rapidly ADV
steadily ADV
repeatedly ADV
gradually ADV
awkwardly ADV
confidently ADV
calmly ADV
lightly ADV
firmly ADV
loosely ADV
wildly ADV
excitedly ADV
aggressively ADV
continuously ADV
alternately ADV
simultaneously ADV
)";

// Irregular verb and noun forms for words the lexicon does not list, form -> lemma.
inline const std::map<std::string, std::string, std::less<>>& irregular() {
  static const std::map<std::string, std::string, std::less<>> m = {
      {"feet", "foot"}, {"teeth", "tooth"}, {"mice", "mouse"}, {"geese", "goose"}, {"knives", "knife"},
      {"wolves", "wolf"}, {"leaves", "leave"}, {"lay", "lie"}, {"flew", "fly"}, {"drew", "draw"}, {"wore", "wear"},
      {"shook", "shake"}, {"rose", "rise"}, {"struck", "strike"}, {"stuck", "stick"}, {"caught", "catch"},
      {"thought", "think"}, {"felt", "feel"}, {"saw", "see"}, {"gave", "give"}, {"led", "lead"},
      {"slid", "slide"}, {"hit", "hit"}, {"hung", "hang"}, {"swam", "swim"}, {"sang", "sing"}};
  return m;
}

inline const std::map<std::string, Entry, std::less<>>& lexicon_map() {
  static const std::map<std::string, Entry, std::less<>> m = [] {
    std::map<std::string, Entry, std::less<>> out;
    std::string_view text = kLexicon;
    while (!text.empty()) {
      const size_t nl = text.find('\n');
      std::string_view line = text.substr(0, nl);
      text.remove_prefix(nl == std::string_view::npos ? text.size() : nl + 1);
      std::vector<std::string_view> f;
      while (!line.empty()) {
        const size_t sp = line.find(' ');
        f.push_back(line.substr(0, sp));
        line.remove_prefix(sp == std::string_view::npos ? line.size() : sp + 1);
      }
      if (f.size() < 2) continue;
      Entry e;
      std::string_view tags = f[1];
      while (!tags.empty()) {
        const size_t bar = tags.find('|');
        e.pos.emplace_back(tags.substr(0, bar));
        tags.remove_prefix(bar == std::string_view::npos ? tags.size() : bar + 1);
      }
      if (f.size() > 2) e.lemma = std::string(f[2]);
      out.emplace(std::string(f[0]), std::move(e));  // the first line of a word wins
    }
    return out;
  }();
  return m;
}

inline bool has(const std::vector<std::string>& v, std::string_view s) { return std::find(v.begin(), v.end(), s) != v.end(); }
inline bool ends_with(std::string_view s, std::string_view suffix) { return s.size() >= suffix.size() && s.substr(s.size() - suffix.size()) == suffix; }
inline bool is_vowel(char c) { return c == 'a' || c == 'e' || c == 'i' || c == 'o' || c == 'u'; }

// Tokens like spaCy's English tokenizer for plain captions: whitespace-separated pieces, with punctuation
// split off, and the clitics 's, 're, 've, 'll, 'd, 'm, n't as tokens of their own.
inline std::vector<std::string> tokenize(std::string_view sentence) {
  std::vector<std::string> out;
  std::string cur;
  const auto flush = [&] {
    if (cur.empty()) return;
    std::string w = std::move(cur);
    cur.clear();
    static constexpr std::string_view clitics[] = {"n't", "'s", "'re", "'ve", "'ll", "'d", "'m"};
    for (std::string_view c : clitics)
      if (w.size() > c.size() && ends_with(w, c)) {
        std::string head = w.substr(0, w.size() - c.size());
        if (c == "n't" && head == "ca") head = "can";
        if (c == "n't" && head == "wo") head = "will";
        out.push_back(std::move(head));
        out.emplace_back(c);
        return;
      }
    out.push_back(std::move(w));
  };
  for (char ch : sentence) {
    const char c = (ch >= 'A' && ch <= 'Z') ? static_cast<char>(ch - 'A' + 'a') : ch;
    if (c == ' ' || c == '\t' || c == '\n' || c == '\r') {
      flush();
    } else if ((c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '\'' || static_cast<unsigned char>(c) >= 0x80) {
      cur.push_back(c);
    } else if (c == '.' && !cur.empty() && cur.back() >= '0' && cur.back() <= '9') {
      cur.push_back(c);  // 1.5
    } else {
      flush();
      out.emplace_back(1, c);
    }
  }
  flush();
  // A quote at a word's start or end is punctuation of its own ("'hello'").
  std::vector<std::string> split;
  for (std::string& w : out) {
    if (w.size() > 1 && w.front() == '\'' && w != "'s" && w != "'re" && w != "'ve" && w != "'ll" && w != "'d" && w != "'m") {
      split.emplace_back("'");
      w.erase(0, 1);
    }
    if (w.size() > 1 && w.back() == '\'') {
      w.pop_back();
      split.push_back(std::move(w));
      split.emplace_back("'");
    } else {
      split.push_back(std::move(w));
    }
  }
  return split;
}

// Lemma of an unknown verb form (-s, -ing, -ed).
inline std::string verb_lemma(const std::string& w) {
  if (const auto it = irregular().find(w); it != irregular().end()) return it->second;
  const auto undouble_or_e = [](std::string stem) {
    const size_t n = stem.size();
    if (n >= 3 && stem[n - 1] == stem[n - 2] && !is_vowel(stem[n - 1]) && stem[n - 1] != 'l' && stem[n - 1] != 's' &&
        stem[n - 1] != 'z' && stem[n - 1] != 'f')
      return stem.substr(0, n - 1);  // stepp -> step, runn -> run
    // e-restoring: a final consonant-vowel-consonant after another consonant or a soft c/g/v/z ("danc", "wav", "mak").
    if (n >= 2) {
      const char last = stem[n - 1];
      if ((last == 'l' && !is_vowel(stem[n - 2]) && stem[n - 2] != 'l' && stem[n - 2] != 'r') || last == 'v' || last == 'z' || (last == 'c' && stem[n - 2] != 'i' && stem[n - 2] != 'a') || (last == 'g' && !is_vowel(stem[n - 2]) && stem[n - 2] != 'n'))
        return stem + "e";
      if (n >= 3 && !is_vowel(stem[n - 3]) && is_vowel(stem[n - 2]) && !is_vowel(last) && last != 'w' && last != 'x' && last != 'y' &&
          (last == 'k' || last == 't' || last == 's' || last == 'd') && stem[n - 2] != 'e' && n <= 4)
        return stem + "e";  // mak -> make, tak -> take, rais (handled by lexicon)
    }
    return stem;
  };
  if (ends_with(w, "ing") && w.size() > 4) return undouble_or_e(w.substr(0, w.size() - 3));
  if (ends_with(w, "ied") && w.size() > 4) return w.substr(0, w.size() - 3) + "y";
  if (ends_with(w, "ed") && w.size() > 3) return undouble_or_e(w.substr(0, w.size() - 2));
  if (ends_with(w, "ies") && w.size() > 4) return w.substr(0, w.size() - 3) + "y";
  if ((ends_with(w, "ches") || ends_with(w, "shes") || ends_with(w, "sses") || ends_with(w, "xes") || ends_with(w, "zes") || ends_with(w, "oes")) && w.size() > 4)
    return w.substr(0, w.size() - 2);
  if (ends_with(w, "s") && !ends_with(w, "ss") && w.size() > 2) return w.substr(0, w.size() - 1);
  return w;
}

inline std::string noun_lemma(const std::string& w) {
  if (const auto it = irregular().find(w); it != irregular().end()) return it->second;
  if (ends_with(w, "ies") && w.size() > 4) return w.substr(0, w.size() - 3) + "y";
  if ((ends_with(w, "ches") || ends_with(w, "shes") || ends_with(w, "sses") || ends_with(w, "xes")) && w.size() > 4)
    return w.substr(0, w.size() - 2);
  if (ends_with(w, "s") && !ends_with(w, "ss") && !ends_with(w, "us") && !ends_with(w, "is") && w.size() > 2) return w.substr(0, w.size() - 1);
  return w;
}

inline bool is_punct(std::string_view w) {
  return !w.empty() && std::none_of(w.begin(), w.end(), [](char c) { return (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || static_cast<unsigned char>(c) >= 0x80; });
}

inline bool is_number(std::string_view w) {
  return !w.empty() && std::all_of(w.begin(), w.end(), [](char c) { return (c >= '0' && c <= '9') || c == '.'; }) && w.front() != '.';
}

// The candidates of a word, without context: lexicon, else the suffix rules (the first is the default).
inline Entry candidates(const std::string& w, TagSource& source) {
  const auto& lex = lexicon_map();
  if (const auto it = lex.find(w); it != lex.end()) {
    source = TagSource::lexicon;
    return it->second;
  }
  source = TagSource::rule;
  if (is_punct(w)) return {{"PUNCT"}, {}};
  if (is_number(w)) return {{"NUM"}, {}};
  if (w == "'s") return {{"PART"}, {}};
  if (w == "n't") return {{"PART"}, "not"};
  if (w == "'re" || w == "'m") return {{"AUX"}, "be"};
  if (w == "'ve") return {{"AUX"}, "have"};
  if (w == "'ll" || w == "'d") return {{"AUX"}, {}};
  if (ends_with(w, "ly") && w.size() > 4) return {{"ADV"}, {}};
  if (ends_with(w, "ing") && w.size() > 4) return {{"VERB", "ADJ"}, verb_lemma(w)};
  if (ends_with(w, "ed") && w.size() > 3) return {{"VERB", "ADJ"}, verb_lemma(w)};
  for (std::string_view s : {"ful", "ous", "ive", "able", "ible", "al", "ish", "less", "ic"})
    if (ends_with(w, s) && w.size() > s.size() + 2) return {{"ADJ"}, {}};
  if (ends_with(w, "s") && !ends_with(w, "ss") && !ends_with(w, "us") && !ends_with(w, "is") && w.size() > 3)
    return {{"NOUN", "VERB"}, {}};  // lemma by the chosen tag
  source = TagSource::fallback;
  return {{"NOUN"}, {}};
}

}  // namespace pos_detail

// Tags every token of the sentence (lower-cased; '-' is kept here, humanml3d_tokens removes it first).
inline std::vector<PosToken> tag_sentence(std::string_view sentence) {
  using namespace pos_detail;
  const std::vector<std::string> words = tokenize(sentence);
  const size_t n = words.size();
  std::vector<Entry> cand(n);
  std::vector<TagSource> src(n);
  for (size_t i = 0; i < n; ++i) cand[i] = candidates(words[i], src[i]);

  std::vector<PosToken> out(n);
  bool seen_verb = false;
  for (size_t i = 0; i < n; ++i) {
    const std::vector<std::string>& c = cand[i].pos;
    const std::string& w = words[i];
    const std::string prev = i > 0 ? out[i - 1].pos : std::string();
    const std::string prev_word = i > 0 ? words[i - 1] : std::string();
    const std::vector<std::string> none;
    const std::vector<std::string>& next = i + 1 < n ? cand[i + 1].pos : none;
    const bool next_nominal = !next.empty() && (has(next, "NOUN") || next.front() == "ADJ") && !has(next, "ADP") && next.front() != "ADV";
    const bool next_np = !next.empty() && (next.front() == "DET" || next.front() == "PRON" || next.front() == "NUM" || next.front() == "ADJ" ||
                                           next.front() == "NOUN");
    const bool after_modifier = prev == "DET" || prev == "ADJ" || prev == "NUM";
    std::string pos = c.front();
    if (c.size() > 1) {
      const bool nv = has(c, "NOUN") && has(c, "VERB");
      const bool inflected_s = ends_with(w, "s") && !ends_with(w, "ss");
      if (w == "left" || w == "right") {
        if (prev == "VERB" || prev == "AUX") pos = "ADV";
        else if (next_nominal && has(next, "NOUN")) pos = "ADJ";
        else if (prev == "DET" || prev == "ADP") pos = "NOUN";
        else pos = "ADV";
      } else if (w == "to") {
        pos = (!next.empty() && has(next, "VERB") && next.front() != "DET" && next.front() != "PRON" && next.front() != "ADJ") ? "PART" : "ADP";
      } else if (w == "both") {
        pos = (i + 1 < n && words[i + 1] == "of") ? "PRON" : "DET";
      } else if (w == "does" || w == "do" || w == "did" || w == "has" || w == "have" || w == "had") {
        const bool aux = i + 1 < n && (words[i + 1] == "not" || words[i + 1] == "n't" || (has(next, "VERB") && next.front() != "NOUN") ||
                                       (w.starts_with("ha") && ends_with(i + 1 < n ? words[i + 1] : std::string(), "ed")));
        pos = aux ? "AUX" : "VERB";
      } else if (w == "like") {
        pos = (prev == "PRON" && prev_word != "someone" && prev_word != "something") ? "VERB" : "ADP";
      } else if (w == "as") {
        pos = (next_np && !(i + 2 < n && (words[i + 2] == "old" || has(cand[i + 2].pos, "NOUN")) && words[i + 1] != "if")) ? "ADP" : "SCONJ";
        if (i + 1 < n && words[i + 1] == "if") pos = "SCONJ";
      } else if (has(c, "ADP") && has(c, "ADV")) {
        pos = next_np ? "ADP" : "ADV";
        if (w == "back" && has(c, "NOUN") && (after_modifier)) pos = "NOUN";
      } else if (has(c, "ADP") && has(c, "SCONJ")) {
        pos = next_np ? "ADP" : "SCONJ";
      } else if (nv) {
        if (after_modifier || (prev == "PART" && prev_word == "'s")) pos = "NOUN";
        else if (prev == "PART" || prev == "AUX") pos = "VERB";
        else if (prev == "PRON") pos = "VERB";                        // "someone walks", "they walk"
        else if (prev == "NOUN") pos = inflected_s ? "VERB" : "NOUN";  // "a person waves", "a hand gesture"
        else if (prev == "VERB") pos = "NOUN";
        else if (prev == "ADP") pos = "NOUN";
        else if (prev == "CCONJ" || prev == "ADV" || prev == "PUNCT" || prev == "SCONJ") pos = (seen_verb && inflected_s) || (!seen_verb && i == 0) ? "VERB" : c.front();
        else if (i == 0) pos = "VERB";  // an imperative: "walk forward"
      } else if (has(c, "ADJ") && has(c, "NOUN")) {
        pos = next_nominal && has(next, "NOUN") ? "ADJ" : (after_modifier || prev == "ADP" ? "NOUN" : c.front());
        if (c.front() == "ADJ" && !after_modifier && !(next_nominal && has(next, "NOUN")) && prev != "ADP") pos = "ADJ";
      } else if (has(c, "ADJ") && has(c, "ADV")) {
        pos = (next_nominal && has(next, "NOUN")) || prev == "DET" || prev == "AUX" ? "ADJ" : "ADV";
      } else if (has(c, "VERB") && has(c, "ADJ")) {  // -ing / -ed
        if (prev == "DET" || (prev == "ADV" && i >= 2 && out[i - 2].pos == "DET")) pos = (next_nominal && has(next, "NOUN")) ? "ADJ" : (ends_with(w, "ing") ? "NOUN" : "ADJ");
        else if (prev == "AUX" && ends_with(w, "ed") && (i < 2 || out[i - 2].pos != "AUX")) pos = "ADJ";
        else pos = "VERB";
        if (prev == "AUX" && ends_with(w, "ing")) pos = "VERB";
      } else if (has(c, "SCONJ") && has(c, "NOUN")) {
        pos = after_modifier ? "NOUN" : "SCONJ";
      } else if (has(c, "DET") && has(c, "PRON")) {
        pos = next_nominal ? "DET" : "PRON";
      } else if (has(c, "DET") && has(c, "SCONJ")) {
        pos = next_nominal ? "DET" : "SCONJ";
      }
    }
    if (pos == "VERB") seen_verb = true;
    PosToken t;
    t.text = w;
    t.pos = pos;
    t.source = src[i];
    if (!cand[i].lemma.empty()) t.lemma = cand[i].lemma;
    else if (pos == "VERB") t.lemma = verb_lemma(w);
    else if (pos == "NOUN") t.lemma = noun_lemma(w);
    else t.lemma = w;
    // A lexicon lemma belongs to the inflected reading; a homograph read otherwise keeps its form's lemma
    // ("steps" NOUN -> "step", "lots" -> "lot"): both come from the lexicon, which lists the shared lemma.
    out[i] = std::move(t);
  }
  return out;
}

// HumanML3D's process_text on the tagger: '-' removed, alphabetic tokens only, NOUN and VERB as their lemma
// except "left", each (word, UPOS). The words are lower case.
inline std::vector<std::pair<std::string, std::string>> humanml3d_tokens(std::string_view caption) {
  std::string s;
  s.reserve(caption.size());
  for (char c : caption)
    if (c != '-') s.push_back(c);
  std::vector<std::pair<std::string, std::string>> out;
  for (const PosToken& t : tag_sentence(s)) {
    if (!t.alphabetic()) continue;
    const bool lemmatise = (t.pos == "NOUN" || t.pos == "VERB") && t.text != "left";
    out.emplace_back(lemmatise ? t.lemma : t.text, t.pos);
  }
  return out;
}

// The lexicon's words (for tests and tools): every word the tagger knows without a suffix rule.
inline std::vector<std::string> lexicon_words() {
  std::vector<std::string> out;
  for (const auto& [w, e] : pos_detail::lexicon_map()) out.push_back(w);
  return out;
}

}  // namespace fcm::text
