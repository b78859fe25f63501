"""The lesson's figures (PNG) and its markdown summary, from the numbers in lesson.json."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tether.atomic import atomic_open, atomic_write

COLORS = {"dqn": "#c0392b", "bc": "#7f8c8d", "bcq": "#2980b9", "cql": "#27ae60", "iql": "#8e44ad",
          "online": "#e67e22"}


def lesson_report(result: dict, out: Path) -> list[Path]:
    """Write OUT/lesson.md and its figures; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    written = []
    md = ["# tether lesson: offline RL, the problem", ""]
    if "two_state" in result:
        written.append(_two_state_figure(result["two_state"], out / "two_state_values.png"))
        md += _two_state_md(result["two_state"])
    if "cartpole" in result:
        cp = result["cartpole"]
        written += [
            _q_curves(cp, out / "cartpole_q.png"),
            _returns(cp, out / "cartpole_returns.png"),
            _online(cp, out / "cartpole_online.png"),
            _sizes(cp, out / "cartpole_sizes.png"),
        ]
        md += _cartpole_md(cp)
    atomic_write(out / "lesson.md", "\n".join(md).encode())
    return [*written, out / "lesson.md"]


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    with atomic_open(path) as f:
        fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _two_state_figure(res: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    labels = ["optimal", "behaviour", "naive Q-iter.", *[f"dqn s{d['seed']}" for d in res["naive_dqn"]["seeds"]], "bc"]
    values = [res["optimal"]["v_s1"], res["behavior"]["v_s1"], res["naive_q"]["v_s1"],
              *[d["v_s1"] for d in res["naive_dqn"]["seeds"]], res["bc"]["v_s1"]]
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.bar(labels, values, color=["#2c3e50", "#7f8c8d", "#c0392b", *["#e74c3c"] * len(res["naive_dqn"]["seeds"]), "#95a5a6"])
    ax.axhline(0, color="black", lw=0.6)
    ax.set_ylabel("exact V(s1)")
    ax.set_title("Two-state MDP: the true value of each learned policy")
    ax.tick_params(axis="x", rotation=30)
    return _save(fig, path)


def _mean_curve(curves: list[list[float]]) -> np.ndarray:
    return np.mean(np.asarray(curves, dtype=float), axis=0)


def _q_curves(cp: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    methods = [m for m in cp["methods"] if "q_ood" in cp["methods"][m]["curves"]]
    fig, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 3.2), sharey=True)
    for ax, name in zip(np.atleast_1d(axes), methods, strict=True):
        c = cp["methods"][name]["curves"]
        for seed_q in c["q_ood"]:
            ax.plot(c["step"], seed_q, color=COLORS.get(name, "black"), lw=0.5, alpha=0.3)
        ax.plot(c["step"], _mean_curve(c["q_data"]), color=COLORS.get(name, "black"), label="q_data")
        ax.plot(c["step"], _mean_curve(c["q_ood"]), color=COLORS.get(name, "black"), ls="--", label="q_ood")
        ax.axhline(cp["value_bound"], color="black", ls=":", label="r_max/(1−γ)")
        ax.set_yscale("symlog", linthresh=10)
        ax.set_title(name)
        ax.set_xlabel("update")
    np.atleast_1d(axes)[0].set_ylabel("mean Q (symlog)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle(f"{cp['dataset']}: Q at logged actions (solid) and at the others (dashed)", y=1.03)
    return _save(fig, path)


def _returns(cp: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    names = list(cp["methods"])
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i, name in enumerate(names):
        r = cp["methods"][name]["returns"]
        ax.bar(i, np.mean(r), yerr=np.std(r), color=COLORS.get(name, "black"), alpha=0.8, capsize=4)
        ax.scatter(np.full(len(r), i), r, color="black", s=10, zorder=3)
    ax.axhline(cp["behavior_return"], color="black", ls=":", label="behaviour")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("return (per seed)")
    ax.set_title("CartPole-v1 return of each learned policy")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _online(cp: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    off, on = cp["methods"]["dqn"]["curves"], cp["online_dqn"]["curves"]
    ax.plot(off["step"], _mean_curve(off["q_ood"]), color=COLORS["dqn"], label="offline dqn q_ood")
    ax.plot(off["step"], _mean_curve(off["q_data"]), color=COLORS["dqn"], ls="--", label="offline dqn q_data")
    ax.plot(on["step"], _mean_curve(on["q_ood"]), color=COLORS["online"], label="online dqn q_ood")
    ax.plot(on["step"], _mean_curve(on["q_data"]), color=COLORS["online"], ls="--", label="online dqn q_data")
    ax.axhline(cp["value_bound"], color="black", ls=":", label="r_max/(1−γ)")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xlabel("update (online: environment steps, one update each)")
    ax.set_title("Off-policy is not offline: the same dqn, online vs offline")
    ax.legend(fontsize=7)
    return _save(fig, path)


def _sizes(cp: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(8, 3.2))
    steps = [s["steps"] for s in cp["sizes"]]
    for s in cp["sizes"]:
        a.scatter([s["steps"]] * len(s["final_q_ood"]), s["final_q_ood"], color=COLORS["dqn"], s=12)
        b.scatter([s["steps"]] * len(s["returns"]), s["returns"], color=COLORS["dqn"], s=12)
    a.axhline(cp["value_bound"], color="black", ls=":")
    a.set_yscale("symlog", linthresh=10)
    a.set_xscale("log")
    a.set_xlabel("dataset steps")
    a.set_ylabel("final q_ood")
    b.axhline(cp["methods"]["bc"]["return_mean"], color=COLORS["bc"], ls="--", label="bc (full data)")
    b.set_xscale("log")
    b.set_xlabel("dataset steps")
    b.set_ylabel("dqn return")
    b.legend(fontsize=8)
    fig.suptitle(f"A large dataset does not solve it (naive dqn, {len(steps)} sizes)")
    return _save(fig, path)


def _two_state_md(res: dict) -> list[str]:
    rows = [
        "## Part 1: the two-state MDP (exact values from s1, γ = 0.9)",
        "",
        "| policy | V(s1) | Q(s2, a2) | action at s2 |",
        "|---|---|---|---|",
        f"| optimal | {res['optimal']['v_s1']:.3f} | {res['optimal']['q'][1][1]:g} (true) | a1 |",
        f"| behaviour | {res['behavior']['v_s1']:.3f} | — | a1 |",
        f"| naive Q-iteration | {res['naive_q']['v_s1']:.3f} | {res['naive_q']['q_s2_a2']:.2f} | {res['naive_q']['action_at_s2']} |",
    ]
    rows += [f"| naive dqn seed {d['seed']} | {d['v_s1']:.3f} | {d['q_s2_a2']:.2f} | {d['action_at_s2']} |"
             for d in res["naive_dqn"]["seeds"]]
    rows += [f"| bc (mean of seeds) | {res['bc']['v_s1']:.3f} | — | a1 |", ""]
    rows += [f"- {line}" for line in res["findings"]]
    return [*rows, "", "![values](two_state_values.png)", ""]


def _cartpole_md(cp: dict) -> list[str]:
    cfg = cp["config"]
    rows = [
        f"## Part 2: CartPole-v1 on `{cp['dataset']}`",
        "",
        f"{cp['steps']} steps, {cp['episodes']} episodes, behaviour return {cp['behavior_return']:.1f}; "
        f"every method: MLP {tuple(cfg['hidden'])}, batch {cfg['batch_size']}, {cfg['train_steps']} "
        f"updates, {cfg['seeds']} seeds, {cfg['eval_episodes']} evaluation episodes per seed.",
        "",
        "| method | return (mean ± std over seeds) | final q_data | final q_ood |",
        "|---|---|---|---|",
    ]
    for name, m in cp["methods"].items():
        qd = f"{np.mean(m['final_q_data']):.3g}" if "final_q_data" in m else "—"
        qo = f"{np.mean(m['final_q_ood']):.3g}" if "final_q_ood" in m else "—"
        rows.append(f"| {name} | {m['return_mean']:.1f} ± {m['return_std']:.1f} | {qd} | {qo} |")
    on = cp["online_dqn"]
    rows.append(f"| dqn online ({on['env_steps']} env steps) | {on['return_mean']:.1f} ± {on['return_std']:.1f} | "
                f"{np.mean(on['final_q_data']):.3g} | {np.mean(on['final_q_ood']):.3g} |")
    rows += ["", f"Value bound r_max/(1−γ) = {cp['value_bound']:.0f}.", ""]
    rows += [f"- {line}" for line in cp["findings"]]
    rows += ["", "![q curves](cartpole_q.png)", "", "![returns](cartpole_returns.png)", "",
             "![online vs offline](cartpole_online.png)", "", "![sizes](cartpole_sizes.png)", ""]
    return rows
