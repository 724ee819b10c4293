"""Parity fixtures for the GRU layers (include/fcm/nn/gru.hpp): torch.nn.GRU, uni- and bidirectional, over
ragged batches through pack_padded_sequence, with a learned initial state as the T2M text-motion evaluator
(Guo et al. 2022) uses it: a Parameter [directions, 1, H] repeated over the batch.
Regenerate: /usr/bin/python3 tests/parity/gen_gru.py

Tensors over time are in the library's layout [B, T, C] (torch's batch_first=True), read back as [B*T, C].
Written per case: x, lengths, y [B, T, dirs*H] (pad_packed_sequence: padded rows 0), last [B, dirs*H] (torch's
h_n[0] then h_n[1], concatenated as the evaluator does), dy, dlast, dx, param.<name> and grad.<name> for
torch's GRU parameters (weight_ih_l0, ..., *_reverse) and for the initial states, named h0_l0 / h0_l0_reverse
([1, H] each). Every gradient is of sum(y * dy) + sum(last * dlast), by torch's autograd in float64."""
import torch
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from fixture_io import save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


class EvaluatorStyleGru(torch.nn.Module):
    """nn.GRU with an optional learned initial state, run over each sample's valid rows."""

    def __init__(self, input_size, hidden, bidirectional, learn_h0, bias=True):
        super().__init__()
        self.gru = torch.nn.GRU(input_size, hidden, batch_first=True, bidirectional=bidirectional, bias=bias)
        self.dirs = 2 if bidirectional else 1
        self.hidden = torch.nn.Parameter(torch.randn(self.dirs, 1, hidden)) if learn_h0 else None

    def forward(self, x, lengths, packed=True):
        h0 = self.hidden.repeat(1, x.shape[0], 1) if self.hidden is not None else None
        if not packed:
            y, last = self.gru(x, h0)
            return y, last
        seq = pack_padded_sequence(x, torch.tensor(lengths), batch_first=True, enforce_sorted=False)
        out, last = self.gru(seq, h0)
        y, _ = pad_packed_sequence(out, batch_first=True, total_length=x.shape[1])
        return y, last  # last [dirs, B, H]


def gru_case(name, batch, time, input_size, hidden, lengths, bidirectional, learn_h0, bias=True, packed=True):
    assert packed or all(n == time for n in lengths)
    m = EvaluatorStyleGru(input_size, hidden, bidirectional, learn_h0, bias)
    with torch.no_grad():  # non-trivial values, so a transposed block or a swapped gate shows
        for p in m.gru.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    suffixes = ["_l0"] + (["_l0_reverse"] if bidirectional else [])
    names = [f"{w}{s}" for s in suffixes for w in ["weight_ih", "weight_hh"] + (["bias_ih", "bias_hh"] if bias else [])]
    assert list(m.gru.state_dict().keys()) == names, m.gru.state_dict().keys()  # the names fcm's visitor gives

    x = torch.randn(batch, time, input_size, requires_grad=True)
    y, h_n = m(x, lengths, packed)
    H = hidden
    for b, n in enumerate(lengths):  # torch's h_n order: [0] forward (after the last valid row), [1] reverse (after row 0)
        assert torch.equal(h_n[0, b], y[b, n - 1, :H])
        if bidirectional:
            assert torch.equal(h_n[1, b], y[b, 0, H:])
        assert torch.count_nonzero(y[b, n:]) == 0
    last = torch.cat(list(h_n), dim=-1)  # [B, dirs*H]
    dy, dlast = torch.randn_like(y), torch.randn_like(last)
    ((y * dy).sum() + (last * dlast).sum()).backward()

    tensors = {"x": x, "lengths": torch.tensor(lengths), "y": y, "last": last, "dy": dy, "dlast": dlast, "dx": x.grad}
    for n, p in m.gru.named_parameters():
        tensors["param." + n], tensors["grad." + n] = p, p.grad
    if learn_h0:
        for d, s in enumerate(suffixes):
            tensors["param.h0" + s], tensors["grad.h0" + s] = m.hidden[d], m.hidden.grad[d]  # [1, H]
    save_case(name, tensors, {"input": input_size, "hidden": hidden, "bidirectional": bidirectional,
                              "learn_h0": learn_h0, "bias": bias, "packed": packed, "lengths": list(lengths)})


gru_case("gru_packed_h0", 3, 5, 4, 3, [3, 5, 1], bidirectional=False, learn_h0=True)
gru_case("gru_full_zero_h0", 2, 4, 3, 3, [4, 4], bidirectional=False, learn_h0=False, packed=False)
gru_case("bigru_packed_h0", 4, 6, 3, 4, [6, 2, 4, 1], bidirectional=True, learn_h0=True)
gru_case("bigru_packed_nobias", 3, 5, 2, 3, [5, 3, 5], bidirectional=True, learn_h0=False, bias=False)
