"""Parity fixtures for the T2M text-motion matching evaluator (Guo et al. 2022) and its converter
scripts/convert-t2m-evaluator.py. The torch model is tests/parity/t2m_reference.py (the original's module
layout, so the original state_dicts load into it); float64, eval mode (dropout off).
Regenerate: /usr/bin/python3 tests/parity/gen_t2m_evaluator.py            (add --verbose for the summaries)
Full size, run at test time, not committed:
            /usr/bin/python3 tests/parity/gen_t2m_evaluator.py --full-size OUT_DIR

What it does (the small case):
 1. builds random-weight encoders of the original layout with small sizes, every value a float32 (so the
    float32 files hold exactly the weights the float64 reference uses), and writes them as a finest.tar of the
    published layout (state_dicts 'movement_encoder', 'motion_encoder', 'text_encoder', Adam state_dicts
    'opt_text_encoder', 'opt_motion_encoder', 'epoch', 'iter') plus a random GloVe subset (our_vab_data.npy,
    our_vab_words.pkl, our_vab_idx.pkl; the words list deliberately not in row order) into a temp dir;
 2. converts them with the converter into fixtures/t2m_evaluator_small_model/ (the directory the C++ loads;
    a sibling of the case folder, not inside it, because save_case and check_fresh.py expect flat folders);
 3. saves case t2m_evaluator_small (see meta.json "files");
 4. checks the round trip (converted files -> reference -> identical embeddings), that every sample's
    embedding is independent of the rest of the batch, and the converter's errors for a missing key, a wrong
    shape, an unexpected key and a vocabulary without 'sos'.
"""
import argparse
import contextlib
import importlib.util
import io
import json
import os
import pickle
import shutil
import tempfile

import numpy as np
import torch

import t2m_reference as ref
from fixture_io import FIXTURES, save_case

HERE = os.path.dirname(os.path.abspath(__file__))
CONVERTER = os.path.join(HERE, "..", "..", "scripts", "convert-t2m-evaluator.py")

SMALL = {"dim_pose": 263, "movement_hidden": 16, "movement_latent": 16, "motion_hidden": 12, "text_hidden": 10,
         "coemb": 8, "word_dim": 6, "pos_dim": 15}
FULL = {"dim_pose": 263, "movement_hidden": 512, "movement_latent": 512, "motion_hidden": 1024, "text_hidden": 512,
        "coemb": 512, "word_dim": 300, "pos_dim": 15}

VOCAB = ["unk", "sos", "eos", "a", "person", "walks", "forward", "left", "hand", "chair", "slowly", "walk", "the",
         "and", "turns", "around", "jumps", "up", "kicks", "with", "his", "right", "leg", "then", "sits", "down", "on",
         "runs", "in", "circle", "waves", "arm", "man", "picks", "something", "back", "stands", "quickly", "knee",
         "ball"]
VOCAB_EXTRA = ["clockwise", "foot", "stair", "throw", "dance", "carefully", "is", "he", "twice", "steps"]  # full: 50

CAPTIONS = [
    # VIP words tagged otherwise (walk/VERB -> Act_VIP, forward/ADV -> Loc_VIP, slowly -> Desc_VIP, ball -> Obj_VIP),
    # an unknown word ('to'), a POS outside POS_enumerator (PART -> OTHER)
    "a/DET person/NOUN walk/VERB forward/ADV slowly/ADV to/PART the/DET ball/NOUN",
    # 23 tokens: cropped to the first 20 (the/DET chair/NOUN quickly/ADV fall off; the unknown "he" stays); CCONJ -> OTHER
    "a/DET man/NOUN walks/VERB forward/ADV then/ADV turns/VERB around/ADV and/CCONJ runs/VERB back/ADV with/ADP "
    "his/PRON right/ADJ hand/NOUN up/ADP then/ADV he/PRON sits/VERB down/ADP on/ADP the/DET chair/NOUN quickly/ADV",
    # exactly 20 tokens: the crop branch of the dataset (sent_len 22, no 'unk' padding)
    "the/DET person/NOUN kicks/VERB with/ADP his/PRON left/ADJ leg/NOUN and/CCONJ then/ADV waves/VERB his/PRON "
    "right/ADJ arm/NOUN in/ADP a/DET circle/NOUN and/CCONJ stands/VERB up/ADP slowly/ADV",
    # one token
    "jumps/VERB",
    # unknown words, one of them a VIP word outside the vocabulary ('floor': unk/OTHER, not Obj_VIP)
    "someone/PRON picks/VERB up/ADP something/NOUN from/ADP the/DET floor/NOUN with/ADP one/NUM knee/NOUN",
]
LENGTHS = [24, 17, 20, 8, 13]  # unsorted, multiples of 4 and not; 24 = T (the conv's own padding at the end)
FULL_CAPTIONS = [CAPTIONS[0], CAPTIONS[1],
                 "he/PRON steps/VERB clockwise/ADV twice/ADV and/CCONJ is/AUX careful/ADJ on/ADP the/DET stair/NOUN"]
FULL_LENGTHS = [196, 60, 120]  # multiples of unit_length, as Text2MotionDatasetV2 cuts them


def load_converter():
    spec = importlib.util.spec_from_file_location("convert_t2m_evaluator", CONVERTER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def f32(t):
    return t.float().double()


def random_models(sizes):
    """Encoders of the original layout with random, float32-representable float64 values (biases and LayerNorm
    non-trivial, so a dropped bias or a swapped gain shows)."""
    movement, motion, text = ref.build(sizes)
    with torch.no_grad():
        for m in (movement, motion, text):
            m.double()
            for name, p in m.named_parameters():
                if name == "hidden":
                    p.copy_(torch.randn_like(p))
                elif name.startswith("output_net.1."):  # LayerNorm
                    p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.2 * torch.randn_like(p))
                elif name.endswith("bias") and not name.startswith("gru."):
                    p.copy_(0.1 * torch.randn_like(p))
                p.copy_(f32(p))
    return movement, motion, text


def write_original_files(folder, models, words, vectors, mean, std, drop=None, reshape=None, extra=None):
    """finest.tar (the published layout), glove/our_vab_{data.npy,words.pkl,idx.pkl}, mean.npy, std.npy.
    drop / reshape / extra corrupt the checkpoint for the error checks: a key to delete, (key, shape) to replace,
    a key to add (all 'module.key')."""
    movement, motion, text = models
    ckpt = {}
    for name, m in (("movement_encoder", movement), ("motion_encoder", motion), ("text_encoder", text)):
        ckpt[name] = type(m.state_dict())((k, v.detach().float().clone()) for k, v in m.state_dict().items())
    ckpt["opt_text_encoder"] = torch.optim.Adam(text.parameters(), lr=1e-4).state_dict()
    ckpt["opt_motion_encoder"] = torch.optim.Adam(motion.parameters(), lr=1e-4).state_dict()
    ckpt["epoch"], ckpt["iter"] = 7, 1234
    if drop:
        module, key = drop.split(".", 1)
        del ckpt[module][key]
    if reshape:
        module, key = reshape[0].split(".", 1)
        ckpt[module][key] = torch.zeros(reshape[1])
    if extra:
        module, key = extra.split(".", 1)
        ckpt[module][key] = torch.zeros(3)
    os.makedirs(os.path.join(folder, "glove"), exist_ok=True)
    torch.save(ckpt, os.path.join(folder, "finest.tar"))
    # rows of the matrix in a shuffled order: word2idx maps each word to its row; the words list stays in VOCAB
    # order, so the converter has to write vocabulary.txt in row order (not in list order)
    perm = np.random.RandomState(len(words)).permutation(len(words))
    data = np.zeros_like(vectors)
    data[perm] = vectors
    np.save(os.path.join(folder, "glove", "our_vab_data.npy"), data)
    with open(os.path.join(folder, "glove", "our_vab_words.pkl"), "wb") as f:
        pickle.dump(list(words), f)
    with open(os.path.join(folder, "glove", "our_vab_idx.pkl"), "wb") as f:
        pickle.dump({w: int(perm[i]) for i, w in enumerate(words)}, f)
    np.save(os.path.join(folder, "mean.npy"), mean)
    np.save(os.path.join(folder, "std.npy"), std)


def run_converter(conv, folder, out, quiet=True):
    return conv.convert(os.path.join(folder, "finest.tar"), os.path.join(folder, "glove"),
                        os.path.join(folder, "mean.npy"), os.path.join(folder, "std.npy"), out, quiet=quiet)


def make_case(sizes, words, captions, lengths, frames):
    """Random models, vocabulary vectors, statistics and raw motions (float32 values, raw past the length 0)."""
    models = random_models(sizes)
    vectors = torch.randn(len(words), sizes["word_dim"]).float().numpy()
    d = sizes["dim_pose"]
    mean = torch.randn(d).float().numpy()
    std = (0.5 + torch.rand(d)).float().numpy()
    raw = torch.from_numpy(mean).double() + torch.from_numpy(std).double() * torch.randn(len(lengths), frames, d)
    raw = raw * (torch.arange(frames)[None, :] < torch.tensor(lengths)[:, None])[..., None]
    return models, vectors, mean, std, raw, [c.split(" ") for c in captions]


def evaluate(models, vectorizer, mean, std, raw, lengths, tokens, dtype=torch.float64):
    movement, motion, text = models
    we, po, cl = ref.caption_inputs(vectorizer, tokens)
    x = ref.normalise(raw.to(dtype), lengths, torch.from_numpy(mean).to(dtype), torch.from_numpy(std).to(dtype))
    t, m, align = ref.embeddings_in_input_order(movement, motion, text, torch.from_numpy(we).to(dtype),
                                                torch.from_numpy(po).to(dtype), torch.from_numpy(cl), x,
                                                np.array(lengths))
    return t, m, align, (we, po, cl, x)


def converted_names(module, name):
    if name == "hidden":
        return [f"{module}.gru.h0_l0", f"{module}.gru.h0_l0_reverse"]
    return [f"{module}.{name}"]


def check_errors(conv, models, words, vectors, mean, std, verbose):
    """The converter's messages for broken inputs; nothing may be written for them."""
    mh, th = SMALL["motion_hidden"], SMALL["text_hidden"]
    cases = [
        ({"drop": "motion_encoder.gru.weight_hh_l0_reverse"}, words,
         f"missing tensor 'motion_encoder.gru.weight_hh_l0_reverse' (expected shape [{3 * mh}, {mh}])"),
        ({"reshape": ("text_encoder.output_net.0.weight", (th, 2 * th + 1))}, words,
         f"tensor 'text_encoder.output_net.0.weight' has shape [{th}, {2 * th + 1}], expected [{th}, {2 * th}]"),
        ({"extra": "movement_encoder.main.1.weight"}, words,
         "unexpected tensor 'movement_encoder.main.1.weight' (not part of the original MovementConvEncoder)"),
        ({}, [w if w != "sos" else "start" for w in words], "the vocabulary has no 'sos'"),
    ]
    for corrupt, vocab, want in cases:
        with tempfile.TemporaryDirectory() as tmp:
            write_original_files(tmp, models, vocab, vectors, mean, std, **corrupt)
            out = os.path.join(tmp, "out")
            try:
                run_converter(conv, tmp, out)
            except conv.ConversionError as e:
                msg = str(e)
            else:
                raise AssertionError(f"the converter accepted a broken input ({corrupt or 'no sos'})")
            assert want in msg, f"expected {want!r} in:\n{msg}"
            assert not os.path.exists(out), "the converter wrote output for a broken input"
            err = io.StringIO()
            with contextlib.redirect_stderr(err):  # the CLI: exit code 2, the same message on stderr
                rc = conv.main(["--checkpoint", os.path.join(tmp, "finest.tar"), "--glove", os.path.join(tmp, "glove"),
                                "--mean", os.path.join(tmp, "mean.npy"), "--std", os.path.join(tmp, "std.npy"),
                                "--out", out])
            assert rc == 2 and want in err.getvalue(), (rc, err.getvalue())
            if verbose:
                print(err.getvalue().rstrip())


def small(verbose):
    torch.manual_seed(0)
    conv = load_converter()
    frames = max(LENGTHS)
    models, vectors, mean, std, raw, tokens = make_case(SMALL, VOCAB, CAPTIONS, LENGTHS, frames)
    movement, motion, text = models
    model_dir = os.path.join(FIXTURES, "t2m_evaluator_small_model")
    shutil.rmtree(model_dir, ignore_errors=True)
    with tempfile.TemporaryDirectory() as tmp:
        write_original_files(tmp, models, VOCAB, vectors, mean, std)
        summary = run_converter(conv, tmp, model_dir, quiet=not verbose)
    check_errors(conv, models, VOCAB, vectors, mean, std, verbose)

    vectorizer = ref.WordVectorizer(VOCAB, vectors.astype(np.float64))
    t, m, align, (we, po, cl, x) = evaluate(models, vectorizer, mean, std, raw, LENGTHS, tokens)
    gt, gm = torch.randn_like(t), torch.randn_like(m)

    def forward_backward(lengths):
        """Embeddings and dL/d(x, every parameter, by converted name) with x = normalise(raw, lengths)."""
        for mod in models:
            mod.zero_grad(set_to_none=True)
        xl = ref.normalise(raw, lengths, torch.from_numpy(mean).double(), torch.from_numpy(std).double())
        xl.requires_grad_(True)
        tl, ml, _ = ref.embeddings_in_input_order(movement, motion, text, torch.from_numpy(we), torch.from_numpy(po),
                                                  torch.from_numpy(cl), xl, np.array(lengths))
        ((tl * gt).sum() + (ml * gm).sum()).backward()
        grads = {}
        for module, mod in (("movement_encoder", movement), ("motion_encoder", motion), ("text_encoder", text)):
            for n, p in mod.named_parameters():
                names = converted_names(module, n)
                for cname, g in zip(names, [p.grad] if len(names) == 1 else [p.grad[0], p.grad[1]]):
                    grads[cname] = g.clone()
        return tl, ml, xl, grads

    t, m, x, grads = forward_backward(LENGTHS)
    # the same with each length first cut to a multiple of unit_length (Text2MotionDatasetV2's 'single' crop):
    # frames from the cut on are padding (0), m_lens // 4 is unchanged; the text side is unchanged too
    lengths_cut = [n // 4 * 4 for n in LENGTHS]
    t_cut, m_cut, x_cut, grads_cut = forward_backward(lengths_cut)
    assert torch.equal(t_cut, t) and not torch.equal(m_cut, m)
    assert all(torch.equal(grads_cut[k], g) for k, g in grads.items() if k.startswith("text_encoder."))
    with torch.no_grad():
        idx = torch.as_tensor(np.argsort(LENGTHS)[::-1].copy())
        movements = torch.zeros(len(LENGTHS), frames // 4, SMALL["movement_latent"])
        movements[idx] = movement(x[idx][..., :-4])

    # round trip: the converted directory gives the same inputs and the same embeddings, to the bit
    back = ref.load_converted(model_dir)
    t2, m2, _, (we2, po2, cl2, _) = evaluate((back["movement"], back["motion"], back["text"]), back["vectorizer"],
                                            back["mean"], back["std"], raw, LENGTHS, tokens)
    assert np.array_equal(we, we2) and np.array_equal(po, po2) and np.array_equal(cl, cl2)
    assert torch.equal(t.detach(), t2) and torch.equal(m.detach(), m2), "converted round trip differs"
    # no sample depends on the rest of its batch (eval mode), so the original's reordering changes nothing
    for b in range(len(LENGTHS)):
        tb, mb, _, _ = evaluate(models, vectorizer, mean, std, raw[b:b + 1], LENGTHS[b:b + 1], tokens[b:b + 1])
        assert torch.allclose(tb[0], t[b].detach(), rtol=1e-12, atol=1e-12)
        assert torch.allclose(mb[0], m[b].detach(), rtol=1e-12, atol=1e-12)
    # float32, as the original runs, stays close to the float64 reference
    f32_models = tuple(ref.build(SMALL))
    for dst, src in zip(f32_models, models):
        dst.float().load_state_dict(src.state_dict())
    t32, mm32, _, _ = evaluate(f32_models, vectorizer, mean, std, raw, LENGTHS, tokens, dtype=torch.float32)
    assert torch.allclose(t32.double(), t.detach(), rtol=1e-4, atol=1e-4)
    assert torch.allclose(mm32.double(), m.detach(), rtol=1e-4, atol=1e-4)

    tensors = {"motion_raw": raw, "lengths": torch.tensor(LENGTHS),
               "movements": movements, "word_embs": we, "pos_ohot": po, "cap_lens": cl,
               "text_emb": t, "motion_emb": m, "align_idx": torch.as_tensor(align),
               "dtext_emb": gt, "dmotion_emb": gm, "dmotion_normalised": x.grad,
               "lengths_cut": torch.tensor(lengths_cut), "motion_emb_cut": m_cut, "dmotion_normalised_cut": x_cut.grad}
    grad_files, grad_cut_files = {}, {}
    for cname, g in grads.items():
        tensors["grad." + cname] = g
        grad_files[cname] = "grad." + cname + ".npy"
        if not cname.startswith("text_encoder."):
            tensors["grad_cut." + cname] = grads_cut[cname]
            grad_cut_files[cname] = "grad_cut." + cname + ".npy"
    meta = {
        "model_dir": "../t2m_evaluator_small_model",
        "sizes": dict(SMALL, unit_length=4, max_text_len=20, vocabulary=len(VOCAB)),
        "batch": len(LENGTHS), "frames": frames, "lengths": LENGTHS, "m_lens_units": [n // 4 for n in LENGTHS],
        "captions": tokens, "cap_lens": cl.tolist(), "align_idx": align.tolist(),
        "evaluator_safetensors_sha256": summary["sha256"],
        "lengths_cut": lengths_cut,
        "gradient_files": grad_files,
        "gradient_files_cut": grad_cut_files,
        "files": {
            "motion_raw": "[B, T, dim_pose] raw features; frames t >= lengths[b] are 0 and are not to be normalised",
            "lengths": "[B] int64 frames per sample (input order)",
            "movements": "[B, T/4, movement_latent] movement encoder output over the whole padded batch (input order)",
            "word_embs": "[B, max_text_len+2, word_dim] word vectors of the sos/eos/unk-padded tokens",
            "pos_ohot": "[B, max_text_len+2, 15] POS one-hots (VIP lists applied)",
            "cap_lens": "[B] int64 sent_len (counts sos and eos)",
            "text_emb": "[B, coemb] text embeddings, input order",
            "motion_emb": "[B, coemb] motion embeddings, input order",
            "align_idx": "[B] int64 np.argsort(lengths)[::-1]: the original returns row r for input sample align_idx[r]",
            "dtext_emb": "[B, coemb] Gt", "dmotion_emb": "[B, coemb] Gm",
            "dmotion_normalised": "[B, T, dim_pose] dL/d of the normalised motion x = (motion_raw - mean) / std "
                                  "(mean/std: the model dir's float32 files, in float64) on frames t < lengths[b], "
                                  "x = 0 on the rest (the dataset pads after normalising); padded frames and the 4 "
                                  "dropped features included; L = sum(text_emb * Gt) + sum(motion_emb * Gm)",
            "grad.<name>": "dL/d parameter, <name> the evaluator.safetensors name, torch's shape "
                           "(h0_l0 / h0_l0_reverse [1, H])",
            "lengths_cut": "[B] int64 lengths cut to a multiple of unit_length (24, 16, 20, 8, 12)",
            "motion_emb_cut": "[B, coemb] motion embeddings when each raw clip is first cut to lengths_cut frames "
                              "(frames from lengths_cut[b] on are padding zeros); text_emb is unchanged",
            "dmotion_normalised_cut": "[B, T, dim_pose] as dmotion_normalised, for the cut lengths",
            "grad_cut.<name>": "as grad.<name>, for the cut lengths; movement_encoder / motion_encoder only "
                               "(the text encoder's gradients are the same as grad.text_encoder.*)",
        },
        "note": "float64 reference on float32-representable weights, eval mode; T = frames is part of the input: "
                "a sample's last movement tokens see the padded frames (zeros) up to T and then the convolutions' "
                "own zero padding, so the original (always T = 196) must be matched with the same T. Two length "
                "conventions: the main set is the wrapper's (get_co_embeddings with m_lens = lengths: frames "
                "t < lengths[b] are data even when lengths[b] is not a multiple of 4, and m_lens // 4 movement "
                "tokens are encoded); the *_cut set cuts each clip to a multiple of 4 first, as "
                "Text2MotionDatasetV2 does before the wrapper sees it (identical for 24, 20 and 8).",
    }
    save_case("t2m_evaluator_small", tensors, meta)
    if verbose:
        print("small: text_emb[0] =", t[0].detach().numpy().round(6).tolist())
        print("small: align_idx =", align.tolist(), "cap_lens =", cl.tolist())


def full_size(out_dir):
    torch.manual_seed(1)
    conv = load_converter()
    words = VOCAB + VOCAB_EXTRA
    frames = 196
    models, vectors, mean, std, raw, tokens = make_case(FULL, words, FULL_CAPTIONS, FULL_LENGTHS, frames)
    os.makedirs(out_dir, exist_ok=True)
    write_original_files(out_dir, models, words, vectors, mean, std)
    conv_dir = os.path.join(out_dir, "converted")
    summary = run_converter(conv, out_dir, conv_dir, quiet=False)
    vectorizer = ref.WordVectorizer(words, vectors.astype(np.float64))
    with torch.no_grad():
        t, m, align, (we, po, cl, _) = evaluate(models, vectorizer, mean, std, raw, FULL_LENGTHS, tokens)
        back = ref.load_converted(conv_dir)
        t2, m2, _, _ = evaluate((back["movement"], back["motion"], back["text"]), back["vectorizer"], back["mean"],
                                back["std"], raw, FULL_LENGTHS, tokens)
        assert torch.equal(t, t2) and torch.equal(m, m2), "converted round trip differs"
        f32_models = tuple(ref.build(FULL))
        for dst, src in zip(f32_models, models):
            dst.float().load_state_dict(src.state_dict())
        t32, m32, _, _ = evaluate(f32_models, vectorizer, mean, std, raw, FULL_LENGTHS, tokens, dtype=torch.float32)
    np.save(os.path.join(out_dir, "motions.npy"), raw.numpy())
    expected = {
        "format": "fcm-t2m-evaluator-expected-1", "model_dir": "converted", "motions": "motions.npy",
        "motions_note": "raw float64 [3, 196, 263]; frames past lengths[b] are 0 and the normalised input is 0 there",
        "frames": frames, "lengths": FULL_LENGTHS, "captions": tokens, "cap_lens": cl.tolist(),
        "align_idx": align.tolist(), "evaluator_safetensors_sha256": summary["sha256"],
        "text_embeddings": t.tolist(), "motion_embeddings": m.tolist(),
        "text_embeddings_float32": t32.double().tolist(), "motion_embeddings_float32": m32.double().tolist(),
        "max_abs_float32_vs_float64": float(max((t32.double() - t).abs().max(), (m32.double() - m).abs().max())),
        "note": "embeddings in input order; float64 torch reference (tests/parity/t2m_reference.py) on the "
                "float32 weights of converted/, and torch float32 as the original evaluator runs",
    }
    with open(os.path.join(out_dir, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
    print(f"full size: wrote {out_dir}/expected.json; float32 vs float64 max |diff| "
          f"{expected['max_abs_float32_vs_float64']:.3g}")


if __name__ == "__main__":
    torch.set_default_dtype(torch.float64)
    ap = argparse.ArgumentParser()
    ap.add_argument("--full-size", metavar="OUT_DIR", help="write the full-size check to OUT_DIR instead")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    if args.full_size:
        full_size(args.full_size)
    else:
        small(args.verbose)
