"""The report of a trained run fine-tuned online (`tether finetune RUN`): OUT/report.html and its
markdown twin, from what the fine-tune wrote (finetune.json, metrics.jsonl). The verdict comes
first: did each seed's greedy policy end above its start; then each seed's start and result, dip
and regrets, each stage's decision, and the online episodes' return chunk by chunk."""

from __future__ import annotations

from pathlib import Path

from tether.engine import RunFolder
from tether.engine.folder import read_json

RECORD_FILE, REPORT_FILE = "finetune.json", "report.html"  # tether.online.STAGES_FILE; the report


def write_run_report(out) -> Path:
    """Write OUT/report.html and OUT/report.md for the fine-tuned run in `out`; the HTML's path."""
    from tether.report.document import Document

    out = Path(out)
    record = read_json(out / RECORD_FILE, "fine-tune record")
    summary, metrics = record["summary"], RunFolder(out).metrics()
    seeds = summary["seeds"]
    doc = Document(f"tether finetune: {record.get('from', 'a run')} in {record.get('env', 'its environment')}")
    judged = [r for r in seeds if "start" in r and "final" in r]
    if judged:
        up = sum(r["final"]["mean"] > r["start"]["mean"] for r in judged)
        m = summary["mean"]
        kind = "yes" if up == len(seeds) else "no" if up == 0 else "unclear"
        doc.verdict(f"The greedy policy ended above its start in {up} of {len(seeds)} seeds: mean return "
                    f"{m['start']:.4g} → {m['final']:.4g} over {summary['eval_episodes']} episodes each, after "
                    f"{record['budget']:,} online steps per seed" + _stated(", mean dip ", m["dip"])
                    + _stated(", mean regret against the start ", m["regret_vs_start"], True) + ".", kind)
    else:
        doc.verdict(f"Not scored (--eval-episodes 0): {record['budget']:,} online steps per seed; the realised "
                    "returns below are the online episodes'.", "unclear")
    doc.bullets([
        "Start and result: each seed's greedy policy, scored from environment seed "
        f"{summary['eval_seed']} on, as `tether evaluate` scores a run; mean and normal 95% interval.",
        "Dip: how far the mean of the online episodes finished in a chunk fell below the start's mean, at "
        "its lowest (they act with the exploring policy, so it includes its noise).",
        "Regret against the start: its mean times the online episodes that finished, less their return "
        "(negative: they earned more); against scratch, the same with the mean episode of the same "
        "algorithm trained online from nothing for the same steps.",
    ])
    doc.heading("Seeds")
    has_scratch = any("regret_vs_scratch" in r for r in seeds)
    header = ["seed", "start [95%]", "result [95%]", "online episodes", "lowest chunk", "dip",
              "regret against the start"] + (["regret against scratch"] if has_scratch else [])
    doc.table(header, [[r["seed"], scored(r.get("start")), scored(r.get("final")), r["online_episodes"],
                        number(r["lowest_chunk"]), number(r["dip"]), number(r["regret_vs_start"], True)]
                       + ([number(r.get("regret_vs_scratch"), True)] if has_scratch else []) for r in seeds])
    rows = record.get("rows", [])
    if rows:
        doc.heading("Stages")
        doc.para(f"{record['stages']} stages; rollback margin {record['margin']:.4g} in return; the log's "
                 f"behaviour {number(record['behavior']['mean'])} [{number(record['behavior']['lower'])}, "
                 f"{number(record['behavior']['upper'])}]; rollbacks: {record['rollbacks']}"
                 + (f"; the gate kept the stage's start in {record['gate_keeps']} of "
                    f"{sum(r.get('gate') is not None for r in rows)} decisions." if record.get("gated") else "; no gate."))
        doc.table(["stage", "seed", "steps", "episodes", "realised [95%]", "floor", "decision"],
                  [[r["stage"], r["seed"], f"{r['steps']:,}", r["episodes"],
                    f"{number(r['realised'])} [{number(r['realised_lower'])}, {number(r['realised_upper'])}]",
                    number(r["floor"]), _decision(r)] for r in rows])
    doc.figure("online.png", _curve(metrics, seeds), "mean return of the online episodes finished in each chunk, "
               "per seed, with the start's greedy mean (dashed)" + ("; stages begin at the dotted lines" if rows
                                                                    else ""))
    path = out / REPORT_FILE
    doc.write(path)
    return path


def number(x, signed: bool = False) -> str:
    """A value as the report and the command state it: 4 significant digits, — for none."""
    return "—" if x is None else (f"{x:+.4g}" if signed else f"{x:.4g}")


def _stated(label: str, x, signed: bool = False) -> str:
    return "" if x is None else label + number(x, signed)


def scored(r: dict | None) -> str:
    """A start's or result's greedy score (run_summary's): mean [95 %], normalized where it can be."""
    if r is None:
        return "not scored"
    bounds = "" if r["lower"] is None else f" [{number(r['lower'])}, {number(r['upper'])}]"
    return number(r["mean"]) + bounds + ("" if "normalized" not in r else f" (normalized {r['normalized']:.1f})")


def _decision(row: dict) -> str:
    if row["rolled_back"]:
        return "rolled back to the stage's start"
    g = row.get("gate")
    if g is None:
        return "kept what it learned (no gate)"
    bounds = "" if g.get("gain_lower") is None else f" [{number(g['gain_lower'], True)}, {number(g['gain_upper'], True)}]"
    gain = "" if g.get("gain") is None else f", FQE gain {number(g['gain'], True)}{bounds}"
    return ("gate: deploy" if g["deploy"] else "gate: keep the start") + gain


def _curve(metrics: list[dict], seeds: list[dict]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    for r, color in zip(seeds, plt.rcParams["axes.prop_cycle"].by_key()["color"] * len(seeds), strict=False):
        lines = [m for m in metrics if m["seed"] == r["seed"] and m.get("episode_return") is not None]
        ax.plot([m["step"] for m in lines], [m["episode_return"] for m in lines], color=color, marker=".",
                label=f"seed {r['seed']}")
        if "start" in r:
            ax.axhline(r["start"]["mean"], color=color, ls="--", lw=1)
    stages = sorted({m.get("stage", 1) for m in metrics})
    for k in stages[:-1]:  # a stage ends where the next begins
        ax.axvline(max(m["step"] for m in metrics if m.get("stage", 1) == k), color="#888", ls=":", lw=1)
    ax.set_xlabel("online steps per seed")
    ax.set_ylabel("episode return")
    ax.legend(fontsize=7)
    return fig
