#!/usr/bin/env python3
"""Converts the text-motion matching evaluator of Guo et al. 2022 (EricGuo5513/text-to-motion,
`t2m/text_mot_match/model/finest.tar` plus the GloVe subset `glove/our_vab_*`) into the directory fcm loads:

    /usr/bin/python3 scripts/convert-t2m-evaluator.py --checkpoint finest.tar --glove glove/ \\
        --mean t2m_mean.npy --std t2m_std.npy --out models/t2m-evaluator

Writes into --out (each file through a temporary file and a rename, so no half-written file ever appears):
  evaluator.json         {"format": "fcm-t2m-evaluator-1", the sizes read from the tensor shapes, "source"}
  evaluator.safetensors  float32, torch's state_dict names prefixed by the module (movement_encoder.,
                         motion_encoder., text_encoder.); the learned initial state `<module>.hidden` [2, 1, H]
                         becomes `<module>.gru.h0_l0` (= hidden[0], [1, H]) and `<module>.gru.h0_l0_reverse`
                         (= hidden[1]); plus `word_vectors` [V, word_dim] in vocabulary order
  vocabulary.txt         V lines: line i + 1 is the word of row i of word_vectors
  mean.npy, std.npy      (dim_pose,) float32: the evaluator's own normalisation (t2m_mean.npy / t2m_std.npy)
The bytes depend only on the inputs (no timestamps, no paths), so converting twice gives identical files.

Every expected tensor is checked (present, floating point, finite, shape consistent with the sizes read from
the anchor tensors); all problems are reported at once, each naming the key and the expected shape, and any
unexpected key is named too. The vocabulary must contain 'unk', 'sos' and 'eos': the original's
WordVectorizer looks every unknown word up as word2vec['unk'] (a KeyError without it), and
Text2MotionDatasetV2 wraps every caption as 'sos/OTHER' + tokens + 'eos/OTHER', padded with 'unk/OTHER' (a
missing sos/eos would silently become 'unk' there, which is never what the published model was trained on).

Safety of the loading. The checkpoint is read with torch.load(map_location='cpu', weights_only=True): torch's
restricted unpickler, which only rebuilds tensors, storages, OrderedDict and plain Python containers and
numbers, so a malicious file cannot run code. The published finest.tar holds only state_dicts (tensors),
Adam state_dicts (tensors, floats, lists, dicts) and two ints. Where weights_only refuses it (torch 1.13's
weights_only unpickler has no float opcode, so it rejects any optimizer state; torch < 1.13 has no
weights_only), the zip archive is read by load_torch_zip_restricted: its own unpickler, which refuses every
global but collections.OrderedDict, torch.Size, torch.<X>Storage and torch._utils._rebuild_tensor_v2 /
_rebuild_parameter, and reads the storages as raw bytes: equally unable to run code. (Passing a restricted
pickle_module to torch.load is not enough: torch 1.13 ignores it unless weights_only is set.) If a checkpoint
needs more, or is a legacy non-zip torch.save file, the load fails and names
--unsafe-full-pickle, which falls back to the full unpickler: only for a file you trust, since full pickle
can execute arbitrary code. The GloVe pickles (our_vab_words.pkl, a list of str; our_vab_idx.pkl, a dict
str -> int) are read with a restricted unpickler that refuses every global except numpy's integer-scalar
reconstruction; our_vab_data.npy, mean and std are read with numpy.load(allow_pickle=False).
"""
import argparse
import collections
import hashlib
import io
import json
import os
import pickle
import sys

import numpy as np

FORMAT = "fcm-t2m-evaluator-1"
UNIT_LENGTH = 4    # options: unit_length (the movement encoder's two stride-2 convolutions)
MAX_TEXT_LEN = 20  # evaluator_wrapper.py: opt.max_text_len
POS_CLASSES = 15   # len(POS_enumerator) in utils/word_vectorizer.py
KERNEL = 4         # MovementConvEncoder: Conv1d(kernel 4, stride 2, padding 1), twice
REQUIRED_WORDS = ("unk", "sos", "eos")


class ConversionError(Exception):
    pass


# ---- reading the inputs ----------------------------------------------------------------------------------

class _PlainUnpickler(pickle.Unpickler):
    """Rebuilds only pickle's own types (list, dict, str, int, ...) and numpy integer / float scalars."""
    _allowed = {("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"), ("numpy", "dtype")}

    def find_class(self, module, name):
        if (module, name) in self._allowed:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name} (only plain lists, dicts, str and "
                                     "numbers are expected in a GloVe subset pickle)")


def load_plain_pickle(path):
    try:
        with open(path, "rb") as f:
            return _PlainUnpickler(f).load()
    except FileNotFoundError:
        raise ConversionError(f"{path}: no such file")
    except (pickle.UnpicklingError, EOFError, ValueError) as e:
        raise ConversionError(f"{path}: cannot read: {e}")


_STORAGE_DTYPES = {"FloatStorage": "float32", "DoubleStorage": "float64", "HalfStorage": "float16",
                   "BFloat16Storage": "bfloat16", "LongStorage": "int64", "IntStorage": "int32",
                   "ShortStorage": "int16", "CharStorage": "int8", "ByteStorage": "uint8", "BoolStorage": "bool"}


def load_torch_zip_restricted(path):
    """Reads a torch.save zip archive (the default format since torch 1.6) without torch's unpickler: the pickle
    may name only collections.OrderedDict, torch.Size, torch.<X>Storage and torch._utils._rebuild_tensor_v2 /
    _rebuild_parameter, and every storage is read as raw bytes from the archive. Nothing can execute code."""
    import zipfile
    import torch

    if not zipfile.is_zipfile(path):
        raise ConversionError(f"{path}: not a torch zip archive (a legacy torch.save file?), so the restricted "
                              "reader cannot open it; if you trust the file, rerun with --unsafe-full-pickle")
    with zipfile.ZipFile(path) as zf:
        pickles = [n for n in zf.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise ConversionError(f"{path}: expected one data.pkl in the archive, found {len(pickles)}")
        prefix = pickles[0][: -len("data.pkl")]

        def rebuild_tensor(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
            return torch.as_strided(storage, tuple(size), tuple(stride), offset).clone()

        def rebuild_parameter(data, requires_grad=False, hooks=None, *rest):
            return data

        class StorageType:
            def __init__(self, dtype):
                self.dtype = getattr(torch, dtype)

        allowed = {("collections", "OrderedDict"): collections.OrderedDict, ("torch", "Size"): torch.Size,
                   ("torch._utils", "_rebuild_tensor_v2"): rebuild_tensor,
                   ("torch._utils", "_rebuild_parameter"): rebuild_parameter}

        class Unpickler(pickle.Unpickler):
            def find_class(self, module, name):
                if module == "torch" and name in _STORAGE_DTYPES:
                    return StorageType(_STORAGE_DTYPES[name])
                if (module, name) in allowed:
                    return allowed[(module, name)]
                raise pickle.UnpicklingError(f"refusing to load global {module}.{name}")

            def persistent_load(self, pid):
                if not (isinstance(pid, tuple) and len(pid) >= 3 and pid[0] == "storage"
                        and isinstance(pid[1], StorageType)):
                    raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")
                raw = bytearray(zf.read(f"{prefix}data/{pid[2]}"))
                dtype = pid[1].dtype
                if not raw:
                    return torch.empty(0, dtype=dtype)
                return torch.frombuffer(raw, dtype=dtype)

        try:
            return Unpickler(io.BytesIO(zf.read(pickles[0])), encoding="utf-8").load()
        except (pickle.UnpicklingError, KeyError, TypeError, ValueError, RuntimeError) as e:
            raise ConversionError(f"{path}: the restricted reader refused it: {e}\nIf you trust the file, rerun "
                                  "with --unsafe-full-pickle (full pickle can execute code).")


def load_checkpoint(path, unsafe=False):
    """torch.load(weights_only=True); where that refuses the file (torch 1.13's weights_only unpickler has no
    float opcode, and the Adam state_dicts hold floats), load_torch_zip_restricted."""
    import torch
    if not os.path.isfile(path):
        raise ConversionError(f"{path}: no such file")
    if unsafe:
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except TypeError:  # torch < 1.13 has no weights_only
            return torch.load(path, map_location="cpu")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (TypeError, pickle.UnpicklingError, RuntimeError):
        return load_torch_zip_restricted(path)


def load_npy(path, what):
    try:
        a = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ConversionError(f"{what} {path}: no such file")
    except ValueError as e:
        raise ConversionError(f"{what} {path}: not a plain .npy array: {e}")
    if not isinstance(a, np.ndarray) or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ConversionError(f"{what} {path}: expected a numeric array, got dtype {getattr(a, 'dtype', type(a))}")
    return a


# ---- the expected tensors --------------------------------------------------------------------------------
# A shape is a tuple of entries: an int, a size name, or (factor, size name). The first tensor (in this order)
# that has a size name as a bare entry defines that size; every other tensor is checked against it.

def _gru(h):
    out = []
    for s in ("_l0", "_l0_reverse"):
        out += [(f"gru.weight_ih{s}", ((3, h), h)), (f"gru.weight_hh{s}", ((3, h), h)),
                (f"gru.bias_ih{s}", ((3, h),)), (f"gru.bias_hh{s}", ((3, h),))]
    return out


def _head(h):
    return [("output_net.0.weight", (h, (2, h))), ("output_net.0.bias", (h,)),
            ("output_net.1.weight", (h,)), ("output_net.1.bias", (h,)),
            ("output_net.3.weight", ("coemb", h)), ("output_net.3.bias", ("coemb",)),
            ("hidden", (2, 1, h))]


SPEC = collections.OrderedDict([
    ("movement_encoder", [
        ("main.0.weight", ("movement_hidden", "movement_input", KERNEL)), ("main.0.bias", ("movement_hidden",)),
        ("main.3.weight", ("movement_latent", "movement_hidden", KERNEL)), ("main.3.bias", ("movement_latent",)),
        ("out_net.weight", ("movement_latent", "movement_latent")), ("out_net.bias", ("movement_latent",)),
    ]),
    ("motion_encoder", [
        ("input_emb.weight", ("motion_hidden", "movement_latent")), ("input_emb.bias", ("motion_hidden",)),
    ] + _gru("motion_hidden") + _head("motion_hidden")),
    ("text_encoder", [
        ("pos_emb.weight", ("word_dim", "pos_dim")), ("pos_emb.bias", ("word_dim",)),
        ("input_emb.weight", ("text_hidden", "word_dim")), ("input_emb.bias", ("text_hidden",)),
    ] + _gru("text_hidden") + _head("text_hidden")),
])


CLASSES = {"movement_encoder": "MovementConvEncoder", "motion_encoder": "MotionEncoderBiGRUCo",
           "text_encoder": "TextEncoderBiGRUCo"}


def _shape_text(spec, sizes):
    parts = []
    for e in spec:
        if isinstance(e, int):
            parts.append(str(e))
        elif isinstance(e, str):
            parts.append(str(sizes[e]) if e in sizes else e)
        else:
            k, name = e
            parts.append(str(k * sizes[name]) if name in sizes else f"{k}*{name}")
    return "[" + ", ".join(parts) + "]"


def check_checkpoint(ckpt):
    """Returns the sizes; raises ConversionError listing every missing, misshapen or unexpected tensor."""
    import torch
    if not isinstance(ckpt, dict):
        raise ConversionError(f"the checkpoint is a {type(ckpt).__name__}, expected the dict torch.save wrote "
                              "(keys text_encoder, motion_encoder, movement_encoder, ...)")
    missing_modules = [m for m in SPEC if m not in ckpt]
    if missing_modules:
        raise ConversionError("the checkpoint has no " + ", ".join(repr(m) for m in missing_modules) +
                              f" (its keys: {', '.join(map(repr, ckpt.keys()))})")
    sizes, problems = {}, []
    for module, entries in SPEC.items():
        sd = ckpt[module]
        if not isinstance(sd, dict):
            problems.append(f"'{module}' is a {type(sd).__name__}, expected a state_dict")
            continue
        for key, spec in entries:
            t = sd.get(key)
            if t is None or not isinstance(t, torch.Tensor):
                continue
            if t.dim() == len(spec):  # bind the sizes this tensor is the first to show
                for e, d in zip(spec, t.shape):
                    if isinstance(e, str) and e not in sizes:
                        sizes[e] = int(d)
    for module, entries in SPEC.items():
        sd = ckpt[module]
        if not isinstance(sd, dict):
            continue
        for key, spec in entries:
            name = f"{module}.{key}"
            want = _shape_text(spec, sizes)
            if key not in sd:
                problems.append(f"missing tensor '{name}' (expected shape {want})")
                continue
            t = sd[key]
            if not isinstance(t, torch.Tensor):
                problems.append(f"'{name}' is a {type(t).__name__}, expected a tensor of shape {want}")
                continue
            got = "[" + ", ".join(str(d) for d in t.shape) + "]"
            if got != want:
                problems.append(f"tensor '{name}' has shape {got}, expected {want}")
            elif not t.is_floating_point():
                problems.append(f"tensor '{name}' has dtype {t.dtype}, expected floating point")
            elif not bool(torch.isfinite(t).all()):
                problems.append(f"tensor '{name}' has non-finite values")
        known = {k for k, _ in entries}
        for key in sd:
            if key not in known:
                problems.append(f"unexpected tensor '{module}.{key}' (not part of the original {CLASSES[module]})")
    if not problems and sizes.get("pos_dim") != POS_CLASSES:
        problems.append(f"tensor 'text_encoder.pos_emb.weight' has {sizes.get('pos_dim')} POS inputs, expected "
                        f"{POS_CLASSES} (len(POS_enumerator) of the original WordVectorizer)")
    if problems:
        raise ConversionError("the checkpoint does not match the T2M evaluator layout:\n  " + "\n  ".join(problems))
    sizes["dim_pose"] = sizes["movement_input"] + 4  # the evaluator drops the 4 foot-contact features
    return sizes


def load_glove(glove_dir, prefix, word_dim):
    """-> (words in row order, vectors [V, word_dim] float32, notes). Reproduces the original's word2vec:
    word2vec[w] = vectors[word2idx[w]] for every w in the words list."""
    vec_path = os.path.join(glove_dir, f"{prefix}_data.npy")
    vectors = load_npy(vec_path, "GloVe vectors")
    words = load_plain_pickle(os.path.join(glove_dir, f"{prefix}_words.pkl"))
    word2idx = load_plain_pickle(os.path.join(glove_dir, f"{prefix}_idx.pkl"))
    if vectors.ndim != 2 or vectors.shape[1] != word_dim:
        raise ConversionError(f"{vec_path}: shape {list(vectors.shape)}, expected [V, {word_dim}] (word_dim from "
                              "text_encoder.pos_emb.weight)")
    if not np.isfinite(vectors).all():
        raise ConversionError(f"{vec_path}: non-finite values")
    if not isinstance(words, (list, tuple)) or not all(isinstance(w, str) for w in words):
        raise ConversionError(f"{prefix}_words.pkl: expected a list of str")
    if not isinstance(word2idx, dict) or not all(isinstance(k, str) for k in word2idx):
        raise ConversionError(f"{prefix}_idx.pkl: expected a dict str -> row index")
    rows, notes, seen = [], [], set()
    for pos, w in enumerate(words):
        if w in seen:
            continue
        seen.add(w)
        if w not in word2idx:
            raise ConversionError(f"word {w!r} of {prefix}_words.pkl has no row in {prefix}_idx.pkl (the original's "
                                  "WordVectorizer would fail the same way)")
        i = word2idx[w]
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < vectors.shape[0]:
            raise ConversionError(f"{prefix}_idx.pkl maps {w!r} to {i!r}, not a row of the {vectors.shape[0]} vectors")
        if w == "" or any(c in w for c in "\n\r"):
            raise ConversionError(f"word {w!r} (row {int(i)}) cannot be one line of vocabulary.txt")
        if "/" in w:
            notes.append(f"word {w!r} contains '/', so no 'word/POS' token can reach it")
        rows.append((int(i), pos, w))
    if len(seen) != len(words):
        notes.append(f"{len(words) - len(seen)} duplicate entries of {prefix}_words.pkl dropped")
    rows.sort()
    order = [i for i, _, _ in rows]
    if order != list(range(vectors.shape[0])):
        used = set(order)
        notes.append(f"word_vectors rebuilt in vocabulary order: {vectors.shape[0] - len(used)} rows of the matrix "
                     f"have no word, {len(order) - len(used)} words share a row")
    missing = [w for w in REQUIRED_WORDS if w not in seen]
    if missing:
        raise ConversionError("the vocabulary has no " + ", ".join(repr(w) for w in missing) + ": the original maps "
                              "unknown words to 'unk' (word_vectorizer.py) and wraps captions in 'sos/OTHER' ... "
                              "'eos/OTHER' (dataset.py, Text2MotionDatasetV2)")
    return [w for _, _, w in rows], np.ascontiguousarray(vectors[order], dtype=np.float32), notes


def load_stats(path, what, dim_pose):
    a = load_npy(path, what)
    if a.shape != (dim_pose,):
        raise ConversionError(f"{what} {path}: shape {list(a.shape)}, expected [{dim_pose}] (dim_pose from "
                              "movement_encoder.main.0.weight: its inputs + 4 foot contacts)")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise ConversionError(f"{what} {path}: non-finite values")
    if what == "std" and not (a > 0).all():
        raise ConversionError(f"std {path}: {int((a <= 0).sum())} entries are <= 0 (the original divides by it)")
    return a


# ---- writing ---------------------------------------------------------------------------------------------

def safetensors_bytes(tensors, metadata=None):
    """The layout include/fcm/io/safetensors.hpp writes: "__metadata__" first, tensors sorted by name with their
    data contiguous in the same order, compact JSON padded with spaces to a multiple of 8 bytes."""
    header, blobs, offset = {}, [], 0
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in sorted(metadata.items())}
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name], dtype="<f4")
        header[name] = {"dtype": "F32", "shape": [int(d) for d in a.shape], "data_offsets": [offset, offset + a.nbytes]}
        blobs.append(a.tobytes())
        offset += a.nbytes
    h = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)
    return len(h).to_bytes(8, "little") + h + b"".join(blobs)


def npy_bytes(a):
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def atomic_write(path, data):
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ---- the conversion --------------------------------------------------------------------------------------

def convert(checkpoint, glove, mean, std, out, glove_prefix="our_vab", unsafe=False, quiet=False):
    """Converts and writes `out`; returns a summary dict. Raises ConversionError on any problem, before writing."""
    ckpt = load_checkpoint(checkpoint, unsafe)
    sizes = check_checkpoint(ckpt)
    words, vectors, notes = load_glove(glove, glove_prefix, sizes["word_dim"])
    mean_a = load_stats(mean, "mean", sizes["dim_pose"])
    std_a = load_stats(std, "std", sizes["dim_pose"])

    tensors = {}
    for module, entries in SPEC.items():
        sd = ckpt[module]
        for key, _ in entries:
            a = sd[key].detach().to("cpu").float().numpy()
            if key == "hidden":  # [2, 1, H]: [0] the forward direction's initial state, [1] the reverse one's
                tensors[f"{module}.gru.h0_l0"] = a[0]
                tensors[f"{module}.gru.h0_l0_reverse"] = a[1]
            else:
                tensors[f"{module}.{key}"] = a
    tensors["word_vectors"] = vectors

    epoch, it = ckpt.get("epoch"), ckpt.get("iter")
    source = (f"converted from {os.path.basename(checkpoint)} (epoch {epoch}, iter {it}) and the GloVe subset "
              f"{glove_prefix}_data.npy [{vectors.shape[0]}, {vectors.shape[1]}] by scripts/convert-t2m-evaluator.py")
    config = collections.OrderedDict([
        ("format", FORMAT), ("dim_pose", sizes["dim_pose"]), ("movement_hidden", sizes["movement_hidden"]),
        ("movement_latent", sizes["movement_latent"]), ("motion_hidden", sizes["motion_hidden"]),
        ("text_hidden", sizes["text_hidden"]), ("coemb", sizes["coemb"]), ("word_dim", sizes["word_dim"]),
        ("pos_dim", sizes["pos_dim"]), ("unit_length", UNIT_LENGTH), ("max_text_len", MAX_TEXT_LEN),
        ("source", source)])
    st = safetensors_bytes(tensors, {"format": FORMAT})
    files = collections.OrderedDict([
        ("evaluator.safetensors", st),
        ("evaluator.json", (json.dumps(config, indent=2, ensure_ascii=False) + "\n").encode("utf-8")),
        ("vocabulary.txt", "".join(w + "\n" for w in words).encode("utf-8")),
        ("mean.npy", npy_bytes(mean_a)),
        ("std.npy", npy_bytes(std_a)),
    ])
    os.makedirs(out, exist_ok=True)
    for name, data in files.items():
        atomic_write(os.path.join(out, name), data)

    extra = [k for k in ckpt if k not in SPEC and k not in ("opt_text_encoder", "opt_motion_encoder", "epoch", "iter")]
    summary = {"out": out, "sizes": {k: v for k, v in config.items() if isinstance(v, int)},
               "vocabulary": len(words), "tensors": len(tensors),
               "parameters": int(sum(v.size for k, v in tensors.items() if k != "word_vectors")),
               "sha256": hashlib.sha256(st).hexdigest(), "bytes": {k: len(v) for k, v in files.items()},
               "notes": notes + ([f"ignored checkpoint entries: {', '.join(map(str, extra))}"] if extra else [])}
    if not quiet:
        s = summary["sizes"]
        print(f"converted {checkpoint} -> {out}")
        print(f"  dim_pose {s['dim_pose']} (movement input {s['dim_pose'] - 4}), movement {s['movement_hidden']}/"
              f"{s['movement_latent']}, motion hidden {s['motion_hidden']}, text hidden {s['text_hidden']}, coemb "
              f"{s['coemb']}, word_dim {s['word_dim']}, pos_dim {s['pos_dim']}, unit_length {UNIT_LENGTH}, "
              f"max_text_len {MAX_TEXT_LEN}")
        print(f"  checkpoint epoch {epoch}, iter {it}; {summary['tensors']} tensors, {summary['parameters']} "
              f"parameters; vocabulary {summary['vocabulary']} words")
        for name, n in summary["bytes"].items():
            print(f"  {name}: {n} bytes")
        for note in summary["notes"]:
            print(f"  note: {note}")
        print(f"  sha256(evaluator.safetensors) = {summary['sha256']}")
    return summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="t2m/text_mot_match/model/finest.tar")
    p.add_argument("--glove", required=True, help="folder holding <prefix>_data.npy, <prefix>_words.pkl, <prefix>_idx.pkl")
    p.add_argument("--glove-prefix", default="our_vab")
    p.add_argument("--mean", required=True, help="the evaluator's mean (HumanML3D: t2m_mean.npy)")
    p.add_argument("--std", required=True, help="the evaluator's std (HumanML3D: t2m_std.npy)")
    p.add_argument("--out", required=True, help="output directory (created if needed)")
    p.add_argument("--unsafe-full-pickle", action="store_true",
                   help="load the checkpoint with full pickle (can run code: trusted files only)")
    a = p.parse_args(argv)
    try:
        convert(a.checkpoint, a.glove, a.mean, a.std, a.out, a.glove_prefix, a.unsafe_full_pickle)
    except ConversionError as e:
        print(f"convert-t2m-evaluator: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
