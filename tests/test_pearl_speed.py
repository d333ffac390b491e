"""What the PEARL step's speed work must keep: the fused twin Q computes what two separate
networks compute (outputs and gradients, at the `cpu` and the paper sizes), and a
checkpoint written before it (tests/fixtures/checkpoint_f42454a: a smoke run of `pearl`
on point-robot, seed 3, two iterations, written by commit f42454a) loads and resumes."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from conftest import assert_matches_recorded, progress_numbers

from drat_cli.bases.pearl.networks import MLP, TwinQ

OLD_RUN = Path(__file__).parent / "fixtures" / "checkpoint_f42454a"


def separate_copies(twin: TwinQ, in_dim: int, hidden: tuple[int, ...]) -> list[MLP]:
    """Q1 and Q2 as two plain MLPs holding the twin's weights."""
    first = hidden[0]
    nets = []
    for k in range(2):
        ref = MLP(in_dim, hidden, 1)
        with torch.no_grad():
            ref.hidden[0].weight.copy_(twin.w0[:, k * first : (k + 1) * first].T)
            ref.hidden[0].bias.copy_(twin.b0[k * first : (k + 1) * first])
            for layer, w, b in zip(ref.hidden[1:], twin.ws, twin.bs, strict=True):
                layer.weight.copy_(w[k].T)
                layer.bias.copy_(b[k, 0])
            ref.last.weight.copy_(twin.w_out[k].T)
            ref.last.bias.copy_(twin.b_out[k, 0])
        nets.append(ref)
    return nets


def assert_rel_close(got: torch.Tensor, want: torch.Tensor, rel: float = 1e-6) -> None:
    """‖got − want‖ within `rel` of ‖want‖ (2-norms over the tensor): float32 sums of the
    wide network's 1024-row weight gradients in another order differ by ~1e-7 of the norm
    (a single element's difference, against the largest element, reached 1.04e-6 at the
    paper sizes on one thread count)."""
    got, want = got.detach().double(), want.detach().double()
    err = float(
        torch.linalg.vector_norm(got - want) / torch.linalg.vector_norm(want).clamp_min(1e-30)
    )
    assert err <= rel, err


# (in_dim, hidden, rows): the sparse point robot's Q input (obs 2 + action 2 + latent 5)
# at the cpu preset (64 × 3, 8 × 128 rows) and at the paper's sizes (300 × 3; fewer rows
# than 16 × 256 to keep the test short, the same shapes otherwise)
SIZES = {"cpu": (9, (64, 64, 64), 1024), "paper": (9, (300, 300, 300), 1024)}


@pytest.mark.parametrize("preset", sorted(SIZES))
def test_fused_twin_q_matches_separate_networks_in_outputs_and_gradients(preset):
    """In float64: the width-1 output layer is an elementwise product and a sum, whose
    weight gradient sums the 1024 rows in another order than a GEMM, which in float32
    alone differs by ~1e-6 of the norm; in float64 any gap is a formula's."""
    in_dim, hidden, rows = SIZES[preset]
    torch.manual_seed(4)
    twin = TwinQ(in_dim, hidden).double()
    nets = [net.double() for net in separate_copies(twin, in_dim, hidden)]
    x = torch.randn(rows, in_dim, requires_grad=True, dtype=torch.float64)
    x_ref = x.detach().clone().requires_grad_(True)
    g_out = torch.randn(2, rows, dtype=torch.float64)
    out = twin(x)
    ref = torch.stack([net(x_ref).squeeze(-1) for net in nets])
    assert_rel_close(out, ref)
    (out * g_out).sum().backward()
    (ref * g_out).sum().backward()
    assert x.grad is not None and x_ref.grad is not None
    assert_rel_close(x.grad, x_ref.grad)
    first = hidden[0]
    for k, net in enumerate(nets):
        assert twin.w0.grad is not None and twin.b0.grad is not None
        assert net.hidden[0].weight.grad is not None and net.hidden[0].bias.grad is not None
        assert_rel_close(twin.w0.grad[:, k * first : (k + 1) * first].T, net.hidden[0].weight.grad)
        assert_rel_close(twin.b0.grad[k * first : (k + 1) * first], net.hidden[0].bias.grad)
        for layer, w, b in zip(net.hidden[1:], twin.ws, twin.bs, strict=True):
            assert w.grad is not None and b.grad is not None
            assert layer.weight.grad is not None and layer.bias.grad is not None
            assert_rel_close(w.grad[k].T, layer.weight.grad)
            assert_rel_close(b.grad[k, 0], layer.bias.grad)
        assert twin.w_out.grad is not None and net.last.weight.grad is not None
        assert_rel_close(twin.w_out.grad[k].T, net.last.weight.grad)


def test_a_checkpoint_written_before_the_speed_work_loads_and_resumes(cli, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(OLD_RUN, old)
    cli("train", "--resume", old, "--quiet", "run.iterations=3")
    fresh = tmp_path / "fresh"
    cli(
        "train",
        *("--env", "point-robot", "--method", "pearl", "--preset", "smoke", "--quiet"),
        *("--seed", "3", "--run-dir", fresh, "run.iterations=3"),
    )
    resumed = progress_numbers(old)
    assert len(resumed) == 3
    assert_matches_recorded(resumed, progress_numbers(fresh))
