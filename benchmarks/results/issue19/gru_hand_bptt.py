"""Could a hand-written GRU beat ATen's on the CPU? Backpropagation through time written out.

    python benchmarks/results/issue19/gru_hand_bptt.py

The agent's GRU is 63% of QMIX's learner step (gru_bound.py). ATen's CPU GRU runs its loop over
time in C++, but each step is several small ops, and autograd records each. This script writes the
whole sequence as one ``torch.autograd.Function``: every step's input gates in one product, then
6 ops per forward step (addmm, add, sigmoid_, addcmul, tanh_, lerp) and 9 per backward step
(the weights' gradients in two products after the loop). It checks values and gradients against
``nn.GRU`` (float32 and float64), then times both in turns in one process (60 rounds, rotating
order) on the learner's shapes ([96, 26, 64]): online forward + backward plus target forward, and
the forward alone without autograd. Not used by the package: it shows whether this route moves
the bound.
"""

from __future__ import annotations

from collections.abc import Callable

import torch as th
from gru_bound import median_ms_in_turns  # this folder: the script's own


class GRUSequence(th.autograd.Function):
    """``nn.GRU`` (one layer, batch first) over whole sequences, with the backward pass by hand."""

    @staticmethod
    def forward(ctx, x, h0, w_ih, w_hh, b_ih, b_hh):
        """Outputs [B, T, H] and last state [B, H] of x [B, T, H_in] from h0 [B, H] (or zeros)."""
        b, t, _ = x.shape
        hd = w_hh.shape[1]
        gi = th.addmm(b_ih, x.transpose(0, 1).reshape(t * b, -1), w_ih.t()).view(t, b, 3 * hd)
        out = x.new_empty(t, b, hd)
        save = any(ctx.needs_input_grad)
        rz_all, n_all, ghn_all = (x.new_empty(t, b, k * hd) for k in (2, 1, 1)) if save else (None, None, None)
        h = x.new_zeros(b, hd) if h0 is None else h0
        for s, (g, o) in enumerate(zip(gi.unbind(0), out.unbind(0))):
            gh = th.addmm(b_hh, h, w_hh.t())
            if save:
                rz = th.add(g[:, : 2 * hd], gh[:, : 2 * hd], out=rz_all[s]).sigmoid_()
                ghn = ghn_all[s].copy_(gh[:, 2 * hd :])
                n = th.addcmul(g[:, 2 * hd :], rz[:, :hd], ghn, out=n_all[s]).tanh_()
            else:
                rz = (g[:, : 2 * hd] + gh[:, : 2 * hd]).sigmoid_()
                n = th.addcmul(g[:, 2 * hd :], rz[:, :hd], gh[:, 2 * hd :]).tanh_()
            h = th.lerp(n, h, rz[:, hd:], out=o)  # n + z * (h - n)
        if save:
            ctx.save_for_backward(x, h0, w_ih, w_hh, out, rz_all, n_all, ghn_all)
        return out.transpose(0, 1), h

    @staticmethod
    @th.autograd.function.once_differentiable
    def backward(ctx, grad_out, grad_h):
        """Gradients wrt x, h0 and the four parameters, stepping back through time."""
        x, h0, w_ih, w_hh, out, rz_all, n_all, ghn_all = ctx.saved_tensors
        t, b, hd = out.shape
        h_prev = th.cat([out.new_zeros(1, b, hd) if h0 is None else h0.unsqueeze(0), out[:-1]])
        rz_factor, n_factor, h_minus_n = rz_all * (1.0 - rz_all), 1.0 - n_all * n_all, h_prev - n_all
        dgh, dgi_n = out.new_empty(t, b, 3 * hd), out.new_empty(t, b, hd)
        go = grad_out.transpose(0, 1)
        dh = grad_h.clone() if grad_h is not None else out.new_zeros(b, hd)
        for s in range(t - 1, -1, -1):
            dh = dh + go[s]
            dhz = dh * rz_all[s, :, hd:]
            d = dgh[s]
            th.mul(dh, h_minus_n[s], out=d[:, hd : 2 * hd])
            dn_pre = th.mul(dh - dhz, n_factor[s], out=dgi_n[s])
            th.mul(dn_pre, ghn_all[s], out=d[:, :hd])
            d[:, : 2 * hd].mul_(rz_factor[s])
            th.mul(dn_pre, rz_all[s, :, :hd], out=d[:, 2 * hd :])
            dh = th.addmm(dhz, d, w_hh)
        flat_dgh = dgh.view(t * b, 3 * hd)
        dgi = th.cat([dgh[..., : 2 * hd], dgi_n], -1).view(t * b, 3 * hd)
        dx = (dgi @ w_ih).view(t, b, -1).transpose(0, 1)
        dw_ih = dgi.t() @ x.transpose(0, 1).reshape(t * b, -1)
        dw_hh = flat_dgh.t() @ h_prev.reshape(t * b, hd)
        return dx, (dh if h0 is not None else None), dw_ih, dw_hh, dgi.sum(0), flat_dgh.sum(0)


def check() -> None:
    """Print the largest differences from ``nn.GRU``: outputs, last state, gradients."""
    th.manual_seed(0)
    for dtype in (th.float32, th.float64):
        gru = th.nn.GRU(64, 64, batch_first=True).to(dtype)
        x = th.randn(96, 26, 64, dtype=dtype, requires_grad=True)
        h0 = th.randn(96, 64, dtype=dtype, requires_grad=True)
        wrt = [x, h0, *gru.parameters()]
        out, h = gru(x, h0.unsqueeze(0))
        g_out, g_h = th.randn_like(out), th.randn_like(h0)
        ref = th.autograd.grad((out * g_out).sum() + (h[0] * g_h).sum(), wrt)
        out2, h2 = GRUSequence.apply(x, h0, *gru.parameters())
        mine = th.autograd.grad((out2 * g_out).sum() + (h2 * g_h).sum(), wrt)
        grad_diff = max(((a - b).abs().max() / a.abs().max()).item() for a, b in zip(ref, mine))
        print(
            f"{dtype}: outputs {(out2 - out).abs().max().item():.1e}, last state {(h2 - h[0]).abs().max().item():.1e}, "
            f"gradients {grad_diff:.1e} of their largest entry"
        )


def main() -> None:
    """Check, then print the medians of both GRUs' times."""
    th.set_num_threads(1)
    check()
    gru = th.nn.GRU(64, 64, batch_first=True)
    x = th.randn(96, 26, 64, requires_grad=True)
    params = list(gru.parameters())

    def aten() -> None:
        out, _ = gru(x)
        out.sum().backward()
        with th.no_grad():
            gru(x)

    def by_hand() -> None:
        out, _ = GRUSequence.apply(x, None, *params)
        out.sum().backward()
        with th.no_grad():
            GRUSequence.apply(x, None, *params)

    def aten_forward() -> None:
        with th.no_grad():
            gru(x)

    def by_hand_forward() -> None:
        with th.no_grad():
            GRUSequence.apply(x, None, *params)

    parts: dict[str, Callable[[], None]] = {
        "nn.GRU: online forward + backward, target forward": aten,
        "by hand: online forward + backward, target forward": by_hand,
        "nn.GRU: forward without autograd": aten_forward,
        "by hand: forward without autograd": by_hand_forward,
    }
    for name, value in median_ms_in_turns(parts).items():
        print(f"{name}: median {value:.2f} ms")


if __name__ == "__main__":
    main()
