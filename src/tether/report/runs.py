"""`tether report`: run folders → one comparison per dataset, with a verdict for each run against BC.

A run folder is read for what it has: config.json (required), metrics.jsonl, diagnostics.json,
evaluation.json, params.msgpack or a checkpoint. Whatever is missing is said in the report."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tether.engine import Settings
from tether.engine import folder as run_files
from tether.report.document import Document

COLORS = ["#c0392b", "#7f8c8d", "#2980b9", "#27ae60", "#8e44ad", "#e67e22", "#16a085", "#2c3e50"]
# two-sided 95% quantiles of Student's t by degrees of freedom (1..30); beyond 30, 1.96 is close
_T95 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042]


@dataclass
class FoundRun:
    """One run folder as the report finds it: what it holds, and what it lacks."""

    path: Path
    config: dict
    metrics: list[dict]
    diagnostics: dict | None
    evaluation: dict | None
    has_params: bool
    last_checkpoint: int | None
    missing: list[str] = field(default_factory=list)

    @property
    def algo(self) -> str:
        return self.config.get("algo", "?")

    @property
    def label(self) -> str:
        name = self.path.name
        return name if self.algo in name else f"{self.algo} ({name})"

    @property
    def seeds(self) -> list[int]:
        return Settings(**self.config["settings"]).seed_values

    @property
    def dataset_key(self) -> str:
        d = self.config.get("dataset") or {}
        return d.get("sha256") or d.get("origin") or "?"

    @property
    def seed_returns(self) -> np.ndarray | None:
        if not self.evaluation:
            return None
        return np.asarray([s["mean"] for s in self.evaluation["seeds"]], dtype=float)

    def curve(self, key: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
        pts = [(m["step"], m[key]) for m in self.metrics
               if m.get("seed") == seed and isinstance(m.get(key), (int, float))]
        if not pts:
            return np.zeros(0), np.zeros(0)
        s, v = zip(*pts, strict=True)
        return np.asarray(s), np.asarray(v, dtype=float)


def read_run_folder(path: str | Path) -> FoundRun:
    """Everything a run folder holds, and a list of what it lacks; not a run folder → ConfigError."""
    folder = run_files.RunFolder(path)
    config = folder.record_dict()
    folder.record()  # the typed record refuses a damaged one by its key; the report reads the table
    missing = []
    metrics = folder.metrics()
    if not folder.has_metrics_file():
        missing.append(f"{run_files.METRICS_FILE} (no training curves)")
    elif not metrics:
        missing.append(f"training metrics: {run_files.METRICS_FILE} is empty")
    diag = folder.diagnostics()
    if diag is None and config.get("diagnostics", {}).get("enabled", False):
        missing.append(f"{run_files.DIAGNOSTICS_FILE} (the run stopped before its first check)")
    evaluation = folder.evaluation()
    last_ckpt = folder.latest_checkpoint_step()
    has_params = folder.has_params()
    steps = config["settings"].get("steps")
    if not has_params:
        where = f"its latest checkpoint is step {last_ckpt}" if last_ckpt else "it has no checkpoint either"
        missing.append(f"{run_files.PARAMS_FILE}: the run did not finish ({where} of {steps})")
    if evaluation is None:
        missing.append(f"{run_files.EVALUATION_FILE} (no evaluation returns)")
    return FoundRun(folder.path, config, metrics, diag, evaluation, has_params, last_ckpt, missing)


def evaluate_missing(runs: list[FoundRun], episodes: int, seed: int = 0, env_id: str | None = None) -> list[str]:
    """Roll out runs that have parameters but no evaluation.json, where the environment is known
    (from --env or the dataset's metadata); saves RUN/evaluation.json. Returns what it did."""
    from tether.engine import Run
    from tether.rollouts import evaluate

    done = []
    for r in runs:
        env = env_id or ((r.config.get("dataset") or {}).get("metadata") or {}).get("env_id")
        if r.evaluation is not None or env is None or not (r.has_params or r.last_checkpoint):
            continue
        writer = run_files.RunFolder(r.path).writer()
        if writer is not None:  # its parameters are about to change, and it is not ours to write
            who = f"process {writer}" if writer > 0 else "another process"
            done.append(f"not evaluated {r.label}: {who} is training it now")
            continue
        result = evaluate(Run.load(r.path), env, episodes=episodes, seed=seed)
        result.save(r.path)
        r.evaluation = result.to_dict()
        r.missing = [m for m in r.missing if not m.startswith(run_files.EVALUATION_FILE)]
        done.append(f"evaluated {r.label} in {env}: {episodes} episodes per seed")
    return done


@dataclass(frozen=True)
class Verdict:
    answer: str  # "yes", "no", "not distinguishable", "reference" or "no verdict"
    text: str

    @property
    def kind(self) -> str:
        return {"yes": "yes", "no": "no"}.get(self.answer, "unclear")


def compare(returns: np.ndarray, reference: np.ndarray) -> tuple[float, float, float]:
    """Difference of means and its 95% interval (Welch's t, seeds as samples)."""
    a, b = np.asarray(returns, float), np.asarray(reference, float)
    diff = a.mean() - b.mean()
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0.0:
        return diff, diff, diff
    df = (va + vb) ** 2 / ((va ** 2) / (len(a) - 1) + (vb ** 2) / (len(b) - 1)) if va + vb > 0 else 1
    t = _T95[min(max(int(df), 1), 30) - 1] if df < 31 else 1.96
    return diff, diff - t * se, diff + t * se


def verdict(run: FoundRun, bc: FoundRun | None) -> Verdict:
    """Does this run beat BC on the same data? From the spread of the seeds' evaluation returns."""
    if bc is run:
        return Verdict("reference", f"{run.label} is the BC reference of this comparison.")
    if bc is None:
        return Verdict("no verdict", f"{run.label}: no verdict — no bc run on this dataset in the "
                                     f"comparison (train one with `tether train --algo bc`).")
    mine, ref = run.seed_returns, bc.seed_returns
    if mine is None or ref is None:
        who = run.label if mine is None else bc.label
        return Verdict("no verdict", f"{run.label}: no verdict — {who} has no evaluation returns.")
    nums = (f"return {mine.mean():.1f} ± {mine.std():.1f} over {len(mine)} seeds vs bc "
            f"{ref.mean():.1f} ± {ref.std():.1f} over {len(ref)}")
    if len(mine) < 2 or len(ref) < 2:
        return Verdict("not distinguishable", f"{run.label} — Beats BC? not distinguishable: {nums}; one seed "
                                              f"shows no spread, so no difference can be told.")
    diff, lo, hi = compare(mine, ref)
    span = f"difference {diff:+.1f}, 95% interval [{lo:+.1f}, {hi:+.1f}]"
    if lo > 0:
        return Verdict("yes", f"{run.label} — Beats BC? yes: {nums}; {span}.")
    if hi < 0:
        return Verdict("no", f"{run.label} — Beats BC? no, it is worse: {nums}; {span}.")
    return Verdict("not distinguishable", f"{run.label} — Beats BC? not distinguishable: {nums}; {span} includes 0.")


def build(runs: list[FoundRun], title: str = "tether report") -> Document:
    """The report of several runs: one comparison per dataset."""
    doc = Document(title)
    groups: dict[str, list[FoundRun]] = {}
    for r in runs:
        groups.setdefault(r.dataset_key, []).append(r)
    for group in groups.values():
        comparison(doc, group)
    return doc


def comparison(doc: Document, group: list[FoundRun], prefix: str = "") -> dict[str, Verdict]:
    """One dataset's runs: summary table, verdicts, alarms, curves, returns. Returns the verdicts."""
    import matplotlib

    matplotlib.use("Agg")
    ds = group[0].config.get("dataset", {})
    name = ds.get("origin") or "dataset"
    doc.heading(f"{prefix}Runs on {name}")
    behavior = ds.get("behavior_return")
    bound = next((r.diagnostics["bound"] for r in group if r.diagnostics), None)
    steps, episodes = ds.get("steps"), ds.get("episodes")
    facts = [f"{steps:,} steps, {episodes:,} episodes" if isinstance(steps, int) and isinstance(episodes, int)
             else "dataset size unknown"]
    if behavior is not None:
        facts.append(f"behaviour return {behavior:.2f}")
    if bound:
        facts.append(f"value bound [{bound[0]:.4g}, {bound[1]:.4g}]")
    doc.para("; ".join(facts) + ".")

    bc = next((r for r in group if r.algo == "bc" and r.seed_returns is not None), None)
    bc = bc or next((r for r in group if r.algo == "bc"), None)
    verdicts = {r.label: verdict(r, bc) for r in group}
    rows = []
    for r in group:
        st = r.config.get("settings", {})
        final = _final_step(r)
        ret = r.seed_returns
        fired = [s for s, a in (r.diagnostics or {}).get("alarm", {}).items() if a]
        rows.append([
            r.label, f"{final:,} / {st.get('steps', 0):,}", len(r.seeds),
            f"{ret.mean():.1f} ± {ret.std():.1f}" if ret is not None else "—",
            f"{np.mean([_last(r, 'q_data', s) for s in r.seeds]):.4g}" if _has(r, "q_data") else "—",
            f"{np.mean([_last(r, 'q_ood', s) for s in r.seeds]):.4g}" if _has(r, "q_ood") else "—",
            (f"{len(fired)}/{len(r.seeds)} seeds" if fired else "no") if r.diagnostics else "not measured",
            verdicts[r.label].answer,
        ])
    doc.table(["run", "steps", "seeds", "return", "final q_data", "final q_ood", "divergence alarm",
               "beats BC?"], rows)
    for r in group:
        v = verdicts[r.label]
        if v.answer != "reference":
            doc.verdict(v.text, v.kind)
    for r in group:
        for s, a in (r.diagnostics or {}).get("alarm", {}).items():
            if a:
                doc.para(f"Divergence alarm: {r.label}, seed {s}, step {a['step']:,}: {a['reason']}.", "alarm")
        stopped = (r.diagnostics or {}).get("stopped")
        if stopped:
            doc.para(f"{r.label} stopped at step {stopped['step']:,} and kept the parameters of step "
                     f"{stopped['kept_step']:,}, the last healthy ones.", "alarm")
        for m in r.missing:
            doc.para(f"{r.label}: missing {m}.", "note")
    if any(r.diagnostics for r in group):
        doc.para("Alarm rule: " + next(r.diagnostics["rule"] for r in group if r.diagnostics) + ".", "note")

    key = _slug(name)
    if any(r.metrics for r in group):
        doc.figure(f"{key}_training.png", _training_figure(group),
                   f"{name}: training losses per seed")
    if any(_has(r, "q_data") for r in group):
        doc.figure(f"{key}_values.png", _values_figure(group, bound),
                   f"{name}: Q at logged actions (solid) and elsewhere (dashed) per seed, the value bound "
                   f"(dotted) and divergence alarms (vertical lines)")
    if any(_has(r, "policy_unsupported") for r in group):
        doc.figure(f"{key}_support.png", _support_figure(group),
                   f"{name}: share of probe states where the policy picks an action the data rarely "
                   f"takes near there")
    if any(r.seed_returns is not None for r in group):
        doc.figure(f"{key}_returns.png", _returns_figure(group, behavior, bc),
                   f"{name}: evaluation return per seed (dots) and mean (bars), behaviour and BC lines")
    return verdicts


def _final_step(r: FoundRun) -> int:
    steps = [m["step"] for m in r.metrics]
    return max(steps) if steps else (r.last_checkpoint or 0)


def _has(r: FoundRun, key: str) -> bool:
    return any(isinstance(m.get(key), (int, float)) for m in r.metrics)


def _last(r: FoundRun, key: str, seed: int) -> float:
    _, v = r.curve(key, seed)
    return float(v[-1]) if len(v) else float("nan")


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)[:60] or "dataset"


def _grid(n: int, width: float = 3.4):
    import matplotlib.pyplot as plt

    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, 2.9 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes.ravel()[:n]


def _training_figure(group: list[FoundRun]):
    fig, axes = _grid(len(group))
    for ax, r in zip(axes, group, strict=True):
        keys = sorted({k for m in r.metrics for k in m if "loss" in k or "penalty" in k})
        for j, k in enumerate(keys):
            for i, s in enumerate(r.seeds):
                x, y = r.curve(k, s)
                ax.plot(x, y, color=COLORS[j % len(COLORS)], lw=0.9, alpha=0.8,
                        label=k if i == 0 else None)
        if keys:
            ax.legend(fontsize=7)
        ax.set_title(r.label, fontsize=9)
        ax.set_xlabel("update")
    return fig


def _values_figure(group: list[FoundRun], bound):
    group = [r for r in group if _has(r, "q_data")]
    fig, axes = _grid(len(group))
    for ax, r in zip(axes, group, strict=True):
        for i, s in enumerate(r.seeds):
            c = COLORS[i % len(COLORS)]
            for key, ls in (("q_data", "-"), ("q_ood", "--")):
                x, y = r.curve(key, s)
                if len(y):
                    ax.plot(x, y, color=c, ls=ls, lw=0.9, label=f"seed {s} {key}" if i < 2 else None)
            fired = (r.diagnostics or {}).get("alarm", {}).get(str(s))
            if fired:
                ax.axvline(fired["step"], color=c, lw=0.8, alpha=0.7)
        if bound:
            for b in bound:
                ax.axhline(b, color="black", ls=":", lw=0.9)
        ax.set_yscale("symlog", linthresh=10)
        ax.set_title(r.label, fontsize=9)
        ax.set_xlabel("update")
        ax.legend(fontsize=6)
    return fig


def _support_figure(group: list[FoundRun]):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.0))
    for j, r in enumerate(group):
        for i, s in enumerate(r.seeds):
            x, y = r.curve("policy_unsupported", s)
            if len(y):
                ax.plot(x, 100 * y, color=COLORS[j % len(COLORS)], lw=0.9, label=r.label if i == 0 else None)
    ax.set_ylabel("% of probe states")
    ax.set_xlabel("update")
    ax.legend(fontsize=7)
    return fig


def _returns_figure(group: list[FoundRun], behavior, bc):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.3 * len(group) + 3, 3.2))
    for i, r in enumerate(group):
        ret = r.seed_returns
        if ret is None:
            continue
        ax.bar(i, ret.mean(), color=COLORS[i % len(COLORS)], alpha=0.75)
        ax.scatter(np.full(len(ret), i), ret, color="black", s=12, zorder=3)
    if behavior is not None:
        ax.axhline(behavior, color="black", ls=":", label="behaviour")
    if bc is not None and bc.seed_returns is not None:
        ax.axhline(bc.seed_returns.mean(), color="#7f8c8d", ls="--", label="bc")
    ax.set_xticks(range(len(group)), [r.label for r in group], rotation=20, fontsize=8)
    ax.set_ylabel("return")
    ax.legend(fontsize=8)
    return fig


def report(paths: list[str | Path], out: str | Path, *, evaluate_episodes: int | None = 10,
           env_id: str | None = None) -> tuple[list[Path], list[FoundRun], list[str]]:
    """Read the run folders, evaluate where possible and missing, write OUT (.html) and its .md twin."""
    runs = [read_run_folder(p) for p in paths]
    notes = evaluate_missing(runs, evaluate_episodes, env_id=env_id) if evaluate_episodes else []
    doc = build(runs)
    return doc.write(Path(out)), runs, notes
