"""The lesson as a report: lesson.html (self-contained) and lesson.md with its PNG figures, from the
numbers in lesson.json and the lesson's own run folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tether.report.document import Document

COLORS = {"dqn": "#c0392b", "bc": "#7f8c8d", "bcq": "#2980b9", "cql": "#27ae60", "iql": "#8e44ad",
          "online": "#e67e22"}


def lesson_report(result: dict, out: Path) -> list[Path]:
    """Write OUT/lesson.html (self-contained) and its twin OUT/lesson.md with the figures beside it;
    the CartPole runs get the run report's comparison, verdicts against BC included."""
    import matplotlib

    matplotlib.use("Agg")
    doc = Document("tether lesson: offline RL, the problem")
    if "two_state" in result:
        _two_state_md(doc, result["two_state"])
        doc.figure("two_state_values.png", _two_state_figure(result["two_state"]),
                   "Two-state MDP: the true value of each learned policy")
    if "cartpole" in result:
        cp = result["cartpole"]
        _cartpole_md(doc, cp)
        for name, fig, caption in (
            ("cartpole_q.png", _q_curves(cp), "Q at logged actions (solid) and at the others (dashed)"),
            ("cartpole_returns.png", _returns(cp), "returns of each learned policy"),
            ("cartpole_online.png", _online(cp), "online vs offline dqn"),
            ("cartpole_sizes.png", _sizes(cp), "a large dataset does not solve it"),
        ):
            doc.figure(name, fig, caption)
        folders = [m["run"] for m in cp["methods"].values() if m.get("run")]
        if folders:
            from tether.report.runs import comparison, read_run_folder

            comparison(doc, [read_run_folder(f) for f in folders], prefix="Part 3: the evidence. ")
    return doc.write(out / "lesson.html", out / "lesson.md", figure_dir=out)


def _two_state_figure(res: dict):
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
    return fig


def _mean_curve(curves: list[list[float]]) -> np.ndarray:
    return np.mean(np.asarray(curves, dtype=float), axis=0)


def _q_curves(cp: dict):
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
    return fig


def _returns(cp: dict):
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
    return fig


def _online(cp: dict):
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
    return fig


def _sizes(cp: dict):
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
    return fig


def _two_state_md(doc: Document, res: dict) -> None:
    doc.heading("Part 1: the two-state MDP (exact values from s1, γ = 0.9)")
    rows = [
        ["optimal", f"{res['optimal']['v_s1']:.3f}", f"{res['optimal']['q'][1][1]:g} (true)", "a1"],
        ["behaviour", f"{res['behavior']['v_s1']:.3f}", "—", "a1"],
        ["naive Q-iteration", f"{res['naive_q']['v_s1']:.3f}", f"{res['naive_q']['q_s2_a2']:.2f}",
         res["naive_q"]["action_at_s2"]],
    ]
    rows += [[f"naive dqn seed {d['seed']}", f"{d['v_s1']:.3f}", f"{d['q_s2_a2']:.2f}", d["action_at_s2"]]
             for d in res["naive_dqn"]["seeds"]]
    rows.append(["bc (mean of seeds)", f"{res['bc']['v_s1']:.3f}", "—", "a1"])
    doc.table(["policy", "V(s1)", "Q(s2, a2)", "action at s2"], rows)
    doc.bullets(res["findings"])


def _cartpole_md(doc: Document, cp: dict) -> None:
    cfg = cp["config"]
    doc.heading(f"Part 2: CartPole-v1 on {cp['dataset']}")
    doc.para(f"{cp['steps']} steps, {cp['episodes']} episodes, behaviour return {cp['behavior_return']:.1f}; "
             f"every method: MLP {tuple(cfg['hidden'])}, batch {cfg['batch_size']}, {cfg['train_steps']} "
             f"updates, {cfg['seeds']} seeds, {cfg['eval_episodes']} evaluation episodes per seed.")
    rows = []
    for name, m in cp["methods"].items():
        qd = f"{np.mean(m['final_q_data']):.3g}" if "final_q_data" in m else "—"
        qo = f"{np.mean(m['final_q_ood']):.3g}" if "final_q_ood" in m else "—"
        alarm = m.get("alarm_steps")
        fired = "—" if alarm is None else f"{sum(a is not None for a in alarm)}/{len(alarm)} seeds"
        rows.append([name, f"{m['return_mean']:.1f} ± {m['return_std']:.1f}", qd, qo, fired])
    on = cp["online_dqn"]
    rows.append([f"dqn online ({on['env_steps']} env steps)", f"{on['return_mean']:.1f} ± {on['return_std']:.1f}",
                 f"{np.mean(on['final_q_data']):.3g}", f"{np.mean(on['final_q_ood']):.3g}", "—"])
    doc.table(["method", "return (mean ± std over seeds)", "final q_data", "final q_ood", "divergence alarm"], rows)
    doc.para(f"Value bound r_max/(1−γ) = {cp['value_bound']:.0f}.")
    doc.bullets(cp["findings"])
