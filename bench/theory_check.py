"""Exact checks of the DRaT paper's Sec. 3 claims on random tabular MDP pairs.

    .venv/bin/python bench/theory_check.py            # writes bench/results/theory_check.json

Nothing here samples trajectories. For a window of H steps from s0, bootstrapped with the
critic V̂(s_H), the DR estimate X_t = α(s_t,a_t) + β(s_t,a_t,s_{t+1}) X_{t+1} with
α = V̂(s) + ρπ(r_j − Q̂) and β = γ ρπ w is affine in its future, so its first and second
moments given s_t follow one backward recursion under the behaviour distribution (μ, P_i):

    m_t(s) = Σ_a μ Σ_s' P_i [α + β m_{t+1}(s')]
    u_t(s) = Σ_a μ Σ_s' P_i [α² + 2 α β m_{t+1}(s') + β² u_{t+1}(s')],

which gives bias, variance and MSE against V_j exactly (IS: V̂ = Q̂ = 0 in α). See
docs/theory-check.md for the set-up and the results.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

S, A, H, GAMMA = 6, 3, 10, 0.9
NOISES = (0.0, 0.1, 0.3, 1.0)  # critic error: Q̂ = Q_j + noise · mean|Q_j| · N(0, 1)
KAPPAS = np.linspace(0.0, 2.0, 401)  # w = κ · (true ratio)
CONSTS = np.linspace(0.0, 3.0, 601)  # w = c everywhere
HORIZONS = (1, 3, 10)  # window lengths for the target comparison
FAMILIES = ("dense", "sparse")
EPS = 1e-8


def draw_pair(rng: np.random.Generator, family: str) -> dict[str, np.ndarray]:
    """Source task i (P_i, behaviour μ) and target task j (P_j, r_j, π) on S states, A actions.

    `dense`: P ~ Dir(1), r_j ~ U(0, 1) on half the (s, a), 0 elsewhere.
    `sparse`: P ~ Dir(0.5) (more deterministic), r_j = U(0.5, 1) at one goal state, else 0.
    Both: P_j = (1 − λ) P_i + λ Dir, λ ~ U(0.1, 0.9); π ~ Dir(1); μ = (1 − κ) π + κ Dir(1),
    κ ~ U(0.1, 0.9) (so ρπ = π/μ ≤ 1/(1 − κ) ≤ 10, below the e^3 clamp of the targets).
    """
    lam, kap = rng.uniform(0.1, 0.9, size=2)
    conc = np.full(S, 1.0 if family == "dense" else 0.5)
    p_i = rng.dirichlet(conc, size=(S, A))
    p_j = (1 - lam) * p_i + lam * rng.dirichlet(conc, size=(S, A))
    if family == "dense":
        r_j = rng.uniform(0, 1, size=(S, A)) * (rng.random((S, A)) < 0.5)
    else:
        r_j = np.zeros((S, A))
        r_j[rng.integers(S)] = rng.uniform(0.5, 1.0, size=A)
    pi = rng.dirichlet(np.ones(A), size=S)
    mu = (1 - kap) * pi + kap * rng.dirichlet(np.ones(A), size=S)
    p_pi = np.einsum("sa,sat->st", pi, p_j)
    v_j = np.linalg.solve(np.eye(S) - GAMMA * p_pi, np.sum(pi * r_j, axis=1))
    q_j = r_j + GAMMA * p_j @ v_j
    return dict(p_i=p_i, p_j=p_j, r_j=r_j, pi=pi, mu=mu, v_j=v_j, q_j=q_j, rho=pi / mu)


def critic(m: dict, noise: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q_hat = m["q_j"] + noise * np.abs(m["q_j"]).mean() * rng.normal(size=(S, A))
    return q_hat, np.sum(m["pi"] * q_hat, axis=1)


def moments(m, w, q_hat, v_hat, steps, boot, keep_all=False):
    """(m, u) after `steps` backward steps from (boot, boot²); `w` is [..., S, A, S]."""
    alpha = v_hat[:, None] + m["rho"] * (m["r_j"] - q_hat)  # [S, A]
    beta = GAMMA * m["rho"][:, :, None] * w  # [..., S, A, S]
    mean = np.broadcast_to(boot, w.shape[:-3] + (S,)).copy()
    sq = mean**2
    history = [mean]
    for _ in range(steps):
        pm = np.einsum("sat,...sat,...t->...sa", m["p_i"], beta, mean)
        pu = np.einsum("sat,...sat,...t->...sa", m["p_i"], beta**2, sq)
        mean = np.sum(m["mu"] * (alpha + pm), axis=-1)
        sq = np.sum(m["mu"] * (alpha**2 + 2 * alpha * pm + pu), axis=-1)
        history.append(mean)
    return (mean, sq, history[::-1]) if keep_all else (mean, sq)


def value_stats(m, mean, sq):
    """Bias², variance, MSE of V̂(s0) against V_j(s0), averaged over s0 uniform."""
    bias2 = ((mean - m["v_j"]) ** 2).mean(-1)
    var = (sq - mean**2).mean(-1)
    return bias2, var, bias2 + var


def target_mse(m, w, down_mean, down_sq):
    """E[(r + γ w Y − Q_j(s0,a0))²] over s0 uniform, a0 ~ μ, s1 ~ P_i, Y the downstream estimate."""
    e = (m["r_j"] - m["q_j"])[:, :, None]
    inner = e**2 + 2 * e * GAMMA * w * down_mean + (GAMMA * w) ** 2 * down_sq
    per_sa = np.einsum("sat,sat->sa", m["p_i"], inner)
    return float(np.sum(m["mu"] * per_sa) / S)


def argmin_grid(grid, y):
    return float(grid[int(np.nanargmin(y))])


def increasing_from(grid, y, start):
    """Is y non-decreasing on grid ≥ start (relative tolerance for round-off)?"""
    seg = y[grid >= start - 1e-12]
    return bool(np.all(np.diff(seg) >= -1e-9 * np.maximum(1.0, np.abs(seg[1:]))))


def zero_crossing(grid, y, near):
    idx = np.nonzero(np.sign(y[:-1]) != np.sign(y[1:]))[0]
    if idx.size == 0:
        return None
    x = grid[idx] - y[idx] * (grid[idx + 1] - grid[idx]) / (y[idx + 1] - y[idx])
    return float(x[np.argmin(np.abs(x - near))])


def drae_weight(m, rho_l):
    """Tabular analogue of clip(p^j(s')/N(s'; s', σ), ρ_l, 1) with σ = the model's own spread:
    the target transition probability relative to its mode, clipped to [ρ_l, 1]."""
    raw = m["p_j"] / m["p_j"].max(axis=-1, keepdims=True)
    return np.clip(raw, rho_l, 1.0)


def rho_l_fixed_point(m, q_hat, v_hat, horizon=H, estimator="dr", iters=50):
    """ρ_l as DRaT sets it (docs/design.md stand-ins: V̂ for V_j, the estimator's own Ṽ(s') for
    V_DR(s')), with Ṽ(s') replaced by its exact conditional mean m_{t+1}(s'); the mean runs
    over every window step under the behaviour occupancy. Iterated like the algorithm's
    iterations from ρ_l = 0."""
    occ = [np.full(S, 1.0 / S)]
    trans = np.einsum("sa,sat->st", m["mu"], m["p_i"])
    for _ in range(horizon - 1):
        occ.append(occ[-1] @ trans)
    zeros = np.zeros_like(q_hat), np.zeros_like(v_hat)
    qh, vh = (q_hat, v_hat) if estimator == "dr" else zeros
    rho_l, change = 0.0, np.inf
    for _ in range(iters):
        _, _, hist = moments(m, drae_weight(m, rho_l), qh, vh, horizon, v_hat, keep_all=True)
        num = (m["rho"] * GAMMA)[:, :, None] * v_hat[None, None, :] - v_hat[:, None, None]
        total = kept = 0.0
        for t in range(horizon):
            den = (GAMMA * m["rho"])[:, :, None] * hist[t + 1][None, None, :]
            ok = np.abs(den) >= EPS
            val = np.clip(np.where(ok, num / np.where(ok, den, 1.0), 0.0), 0.0, 1.0)
            prob = occ[t][:, None, None] * m["mu"][:, :, None] * m["p_i"]
            total += float(np.sum(prob * val * ok))
            kept += float(np.sum(prob * ok))
        new = total / kept if kept > 0 else 0.0
        change, rho_l = abs(new - rho_l), new
        if change < 1e-12:
            break
    return rho_l, change


def pointwise_first_step(m, q_hat, v_hat, horizon):
    """First step from each s0: the exact MSE-minimising weight x*(s0,a,s') (the rest of the
    window at the true weights), Eq. 10's ρ_var with the true V_j and Ṽ(s') = E[V_DR(s')|s'],
    Eq. 9's ρ̂*, and the true ratio ρ_d. With horizon 1, Ṽ(s') = V̂(s') is deterministic."""
    true_w = m["p_j"] / m["p_i"]
    d_mean, d_sq = moments(m, true_w, q_hat, v_hat, horizon - 1, v_hat)
    alpha = v_hat[:, None] + m["rho"] * (m["r_j"] - q_hat)
    k = (GAMMA * m["rho"])[:, :, None]
    x_star = (m["v_j"][:, None, None] - alpha[:, :, None]) * d_mean / (k * d_sq)
    ev = (m["p_j"] @ m["v_j"])[:, :, None]
    den = k * d_mean[None, None, :]
    ok = np.abs(den) >= EPS
    rho_var = np.where(ok, (k * ev - m["v_j"][:, None, None]) / np.where(ok, den, 1.0), np.nan)
    eq9 = (GAMMA * m["v_j"][None, None, :] - m["r_j"][:, :, None]) / (2 * GAMMA * d_mean)
    prob = m["mu"][:, :, None] * m["p_i"] / S
    inside = (rho_var <= x_star) & (x_star <= true_w)
    rel9 = np.abs(eq9 - x_star) / np.maximum(np.abs(x_star), 1e-12)
    return {
        "frac_in_interval": float(np.sum(prob * inside)),
        "frac_rho_var_le_rho_d": float(np.sum(prob * (rho_var <= true_w))),
        "frac_rho_var_le_opt": float(np.sum(prob * (rho_var <= x_star))),
        "frac_opt_le_rho_d": float(np.sum(prob * (x_star <= true_w))),
        "frac_eq9_within_10pct": float(np.sum(prob * (rel9 <= 0.1))),
    }


def check_pair(m, q_hat, v_hat) -> dict:
    true_w = m["p_j"] / m["p_i"]
    out: dict = {}
    # (1) scaled true weights w = κ ρ_d: κ = 1 is unbiased; the paper's interval is [κ_var, 1]
    mean, sq = moments(m, KAPPAS[:, None, None, None] * true_w, q_hat, v_hat, H, v_hat)
    b2, var, mse = value_stats(m, mean, sq)
    k_star, k_var = argmin_grid(KAPPAS, mse), argmin_grid(KAPPAS, var)
    i1 = int(np.argmin(np.abs(KAPPAS - 1.0)))
    out["scaled"] = {
        "k_star": k_star,
        "k_var": k_var,
        "in_interval": min(k_var, 1.0) <= k_star <= max(k_var, 1.0),
        "ordered_interval": k_var <= k_star <= 1.0,
        "var_increasing_from_k_var": increasing_from(KAPPAS, var, k_var),
        "var_increasing_from_1": increasing_from(KAPPAS, var, 1.0),
        "mse_ratio_opt_to_unbiased": float(mse.min() / mse[i1]),
        "var_ratio_1_to_0": float(var[i1] / max(var[0], 1e-300)),
        "bias2_at_1": float(b2[i1]),
    }
    # (2) one constant weight c on every step (what DRaE does where w_d falls to ρ_l)
    mean, sq = moments(m, CONSTS[:, None, None, None] * np.ones((S, A, S)), q_hat, v_hat, H, v_hat)
    b2, var, mse = value_stats(m, mean, sq)
    c_star, c_var = argmin_grid(CONSTS, mse), argmin_grid(CONSTS, var)
    c_unb = zero_crossing(CONSTS, (mean - m["v_j"]).mean(-1), c_star)
    rho_l, rho_l_change = rho_l_fixed_point(m, q_hat, v_hat)
    out["constant"] = {
        "c_star": c_star,
        "c_var": c_var,
        "c_unbiased": c_unb,
        "rho_l": rho_l,
        "rho_l_change_last_iter": rho_l_change,
        "in_var_unbiased": c_unb is not None and min(c_var, c_unb) <= c_star <= max(c_var, c_unb),
        "in_rho_l_1": rho_l <= c_star <= 1.0,
        "var_increasing_from_c_var": increasing_from(CONSTS, var, c_var),
    }
    # (3) the paper's per-transition interval at the first step
    out["pointwise"] = {str(h): pointwise_first_step(m, q_hat, v_hat, h) for h in (1, H)}
    i_rho_l = int(np.argmin(np.abs(CONSTS - rho_l)))
    out["constant"]["mse_rho_l/mse_c_star"] = float(mse[i_rho_l] / mse.min())
    out["constant"]["mse_1/mse_c_star"] = float(
        mse[int(np.argmin(np.abs(CONSTS - 1.0)))] / mse.min()
    )
    out["targets"] = {str(h): target_table(m, q_hat, v_hat, h) for h in HORIZONS}
    return out


def target_table(m, q_hat, v_hat, horizon) -> dict:
    """Critic-target MSE vs Q_j(s0, a0) (first step of a window) and value MSE vs V_j(s0)."""
    true_w = m["p_j"] / m["p_i"]
    zq, zv = np.zeros_like(q_hat), np.zeros_like(v_hat)
    rho_l, _ = rho_l_fixed_point(m, q_hat, v_hat, horizon)
    rho_l_is, _ = rho_l_fixed_point(m, q_hat, v_hat, horizon, estimator="is")
    ones = np.ones((S, A, S))
    cases = {
        "dr (true ratio)": (true_w, q_hat, v_hat),
        "dr (w_d = 1)": (ones, q_hat, v_hat),
        "drae": (drae_weight(m, rho_l), q_hat, v_hat),
        "is (drae weights)": (drae_weight(m, rho_l_is), zq, zv),
        "is (true ratio)": (true_w, zq, zv),
    }
    tmse = {"td": target_mse(m, ones, v_hat[None, None, :], (v_hat**2)[None, None, :])}
    vmse = {"td": float(((v_hat - m["v_j"]) ** 2).mean())}  # td's value estimate is V̂ itself
    for name, (w, qh, vh) in cases.items():
        d_mean, d_sq = moments(m, w, qh, vh, horizon - 1, v_hat)
        tmse[name] = target_mse(m, w, d_mean[None, None, :], d_sq[None, None, :])
        vmse[name] = float(value_stats(m, *moments(m, w, qh, vh, horizon, v_hat))[2])
    return {"target_mse": tmse, "value_mse": vmse, "rho_l": rho_l}


def summarise(rows: list[dict]) -> dict:
    def frac(key, sub):
        return float(np.mean([bool(r[key][sub]) for r in rows]))

    def quant(key, sub):
        vals = np.array([r[key][sub] for r in rows if r[key][sub] is not None], dtype=float)
        return [float(x) for x in np.quantile(vals, [0.1, 0.5, 0.9])] if vals.size else None

    return {
        "scaled": {
            "frac_k_star_in_[k_var,1]": frac("scaled", "in_interval"),
            "frac_k_var<=k_star<=1": frac("scaled", "ordered_interval"),
            "frac_var_increasing_from_k_var": frac("scaled", "var_increasing_from_k_var"),
            "frac_var_increasing_from_1": frac("scaled", "var_increasing_from_1"),
            "frac_k_star<1": float(np.mean([r["scaled"]["k_star"] < 1.0 for r in rows])),
            "k_star_q10_50_90": quant("scaled", "k_star"),
            "k_var_q10_50_90": quant("scaled", "k_var"),
            "mse_opt/mse_unbiased_q10_50_90": quant("scaled", "mse_ratio_opt_to_unbiased"),
            "var(k=1)/var(k=0)_q10_50_90": quant("scaled", "var_ratio_1_to_0"),
        },
        "constant": {
            "frac_c_star_in_[c_var,c_unbiased]": frac("constant", "in_var_unbiased"),
            "frac_unbiased_constant_exists": float(
                np.mean([r["constant"]["c_unbiased"] is not None for r in rows])
            ),
            "frac_c_star_in_[rho_l,1]": frac("constant", "in_rho_l_1"),
            "frac_var_increasing_from_c_var": frac("constant", "var_increasing_from_c_var"),
            "c_star_q10_50_90": quant("constant", "c_star"),
            "c_var_q10_50_90": quant("constant", "c_var"),
            "c_unbiased_q10_50_90": quant("constant", "c_unbiased"),
            "rho_l_q10_50_90": quant("constant", "rho_l"),
            "mse(rho_l)/mse(c_star)_q10_50_90": quant("constant", "mse_rho_l/mse_c_star"),
            "mse(1)/mse(c_star)_q10_50_90": quant("constant", "mse_1/mse_c_star"),
            "rho_l_max_last_change": float(
                max(r["constant"]["rho_l_change_last_iter"] for r in rows)
            ),
        },
        "pointwise": {
            h: {k: float(np.mean([r["pointwise"][h][k] for r in rows])) for k in first}
            for h, first in rows[0]["pointwise"].items()
        },
        "targets": {
            h: summarise_targets([r["targets"][h] for r in rows]) for h in rows[0]["targets"]
        },
    }


def summarise_targets(rows: list[dict]) -> dict:
    names = list(rows[0]["target_mse"])
    tm = {n: np.array([r["target_mse"][n] for r in rows]) for n in names}
    vm = {n: np.array([r["value_mse"][n] for r in rows]) for n in names}
    best = np.argmin(np.stack([tm[n] for n in names]), axis=0)
    return {
        "target_mse_median": {n: float(np.median(tm[n])) for n in names},
        "value_mse_median": {n: float(np.median(vm[n])) for n in names},
        "frac_best_target": {n: float(np.mean(best == i)) for i, n in enumerate(names)},
        "frac_drae_beats_td": float(np.mean(tm["drae"] < tm["td"])),
        "frac_drae_beats_dr": float(np.mean(tm["drae"] < tm["dr (true ratio)"])),
        "frac_drae_beats_dr_w1": float(np.mean(tm["drae"] < tm["dr (w_d = 1)"])),
        "rho_l_median": float(np.median([r["rho_l"] for r in rows])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "theory_check.json")
    )
    args = parser.parse_args()
    start = time.time()
    results: dict = {}
    spread = {}
    for f_idx, family in enumerate(FAMILIES):
        rng = np.random.default_rng([args.seed, f_idx])
        pairs = [draw_pair(rng, family) for _ in range(args.pairs)]
        spread[family] = {
            "median_mean_V_j": float(np.median([m["v_j"].mean() for m in pairs])),
            "median_std_over_mean_V_j": float(
                np.median([m["v_j"].std() / m["v_j"].mean() for m in pairs])
            ),
        }
        for noise in NOISES:
            crng = np.random.default_rng([args.seed, f_idx, int(noise * 1000)])
            rows = [check_pair(m, *critic(m, noise, crng)) for m in pairs]
            results[f"{family}/critic_noise_{noise:g}"] = summarise(rows)
    report = {
        "setup": {
            "pairs": args.pairs,
            "seed": args.seed,
            "states": S,
            "actions": A,
            "horizon": H,
            "gamma": GAMMA,
            "critic_noise": list(NOISES),
            "families": list(FAMILIES),
            "target_horizons": list(HORIZONS),
            "value_scale": spread,
            "kappa_grid": [0.0, 2.0, len(KAPPAS)],
            "constant_grid": [0.0, 3.0, len(CONSTS)],
        },
        "results": results,
        "seconds": round(time.time() - start, 1),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
