// Text encoders (the TextEncoder slot): the tokenizer and vocabulary, the learned word-level encoder (the
// default: no pretrained model can be downloaded here) and precomputed token features (how real T5 features
// computed elsewhere plug in); the POS tagger of HumanML3D-style caption tokens. docs/text.md.
#pragma once

#include "fcm/text/concepts.hpp"
#include "fcm/text/pos_tagger.hpp"
#include "fcm/text/precomputed.hpp"
#include "fcm/text/vocabulary.hpp"
#include "fcm/text/word_encoder.hpp"
