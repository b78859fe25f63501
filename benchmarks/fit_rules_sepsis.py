"""`tether fit`'s SPIBB path on ICU-Sepsis logs, replayed under other rules for choosing and deciding.

On the clinicians' logs, every fit so far chose a Π_b-SPIBB table as its offline-RL finalist and
decided on it (fit-sepsis-paired: 10 of 10 logs). The engine candidates (BC, CQL, IQL) take most
of a fit's 7–8 minutes and were never the finalist. This script replays only the SPIBB path, with
fit's own functions and seeds:

- the split (pipeline.split_episodes, the shares given);
- Π_b-SPIBB at each N∧ of the standard grid, planned on the training part (table_candidates);
- their count-model estimates on the selection part, the training part as fallback;
- each planned again on the training and selection parts, and estimated on the test part,
  that union as fallback.

That takes about 45 s a log. Then each rule is applied to the same numbers:

- choosers: `pessimistic`, fit's rule since the split became 70/10/20 (pipeline.finalist), picks,
  of the tables whose estimated gain on the selection part is positive, the largest count-model
  value on that part with no fallback, every pair it never shows ending the episode at the lowest
  return (with no limit on how often: a ranking, not an estimate); `surest`, fit's rule before,
  picks the largest lower end of the gain's two-sided 95 % interval on the selection part;
  `bound` picks the largest one-sided 95 % bound; `largest` picks the largest gain;
- deciding tests: `two-sided` needs the 2.5 % quantile of the test part's gain above 0 (fit's
  rule until c6171c1), `one-sided` its 5 % quantile (fit's rule since).

Two things are left out. The replay assumes the check against BC passes whenever the gain over the
behaviour does; in fit-sepsis-paired, every deployed SPIBB's one-sided bound over BC was at least
+0.008. And a log whose SPIBB fails the test keeps the behaviour here, where a fit could still
choose BC.

`--folds K` also replays a design fit does not have, for the N∧ the surest and the pessimistic
choosers choose: the test part cut into K folds, the table planned K times, each on everything
but one fold (the training, selection and other test folds), and estimated on that fold with its
planning data as fallback.
The policy it would deploy draws one of the K tables uniformly at the start of each episode; that
mixture's value is the mean of the K values, estimated by the mean of the folds' estimates (the
folds are disjoint, so their resamples combine one by one). Each table is planned on (1 − s/K)
of the log, where s is the test share, and the mixture is still judged on data none of its
tables saw.

A row `fixed N∧ = 10` is not a rule: it is the best N∧ in hindsight, to show what the choice
costs. With the two-sided test and the surest chooser, this replay gave the same decision,
choice and true value as every row of fit-sepsis-paired (log seeds 0–9).

    .venv/bin/python benchmarks/fit_rules_sepsis.py --seeds 10 --out benchmarks/results/fit-rules-sepsis
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_sepsis import log, record  # noqa: E402
from tether.pipeline import SPLIT  # noqa: E402

CHOOSERS = {"pessimistic": "pessimistic", "surest": "lo95", "bound": "lo90", "largest": "gain"}
CROSS_FITTED = ("surest", "pessimistic")  # the choosers whose choice --folds cross-fits
TESTS = {"two-sided": "lo95", "one-sided": "lo90"}


def estimates(candidates, part, fallback, support, seed: int) -> list[dict]:
    """Each candidate's count-model estimate on `part` and its paired gain over the behaviour's
    observed mean: the value, its two-sided 95 % interval, the gain and its 2.5 % and 5 % quantiles."""
    from tether.ope.core import paired_bound, paired_gain
    from tether.ope.evaluate import evaluate

    ev = evaluate([c.ope_policy() for c in candidates], part, ["model"], names=[c.name for c in candidates],
                  bootstrap=400, seed=seed, behavior=support(part), confidence=0.95, model_fallback=fallback,
                  model_unseen="worst")
    out = []
    for p in ev.policies:
        e = p.estimates["model"]
        out.append({"value": e.value, "lower": e.lower, "upper": e.upper, "gain": e.value - ev.behavior.value,
                    "lo95": paired_gain(e, ev.behavior, 0.95)[1], "lo90": paired_bound(e, ev.behavior, 0.95)})
    return out


def replay(seed: int, shares: tuple[float, float, float], folds: int = 0) -> dict:
    """One log's SPIBB path: each N∧'s true values and its selection and test estimates."""
    from tether import pipeline

    ds = log("clinicians", seed, None)
    pipeline.SPLIT = shares  # split_episodes reads it
    spend = pipeline.BUDGETS["standard"]
    support, truth = pipeline.whole_log_support(ds), pipeline.simulator_truth(ds)
    t0 = time.perf_counter()
    parts = pipeline.split_episodes(ds, seed)
    train, select, test = (ds.select_episodes(parts[k]) for k in ("train", "select", "test"))
    both = ds.select_episodes(np.sort(np.concatenate([parts["train"], parts["select"]])))
    planned, _ = pipeline.table_candidates(train, spend, lambda _: None)
    again, _ = pipeline.table_candidates(both, spend, lambda _: None)
    chosen_on = estimates(planned, select, train, support, seed)
    for c, v in zip(chosen_on, pipeline.pessimistic_values([c.ope_policy() for c in planned], select, seed),
                    strict=True):
        c["pessimistic"] = v
    decided_on = estimates(again, test, both, support, seed)
    row = {"seed": seed, "shares": list(shares), "behaviour_true": float(ds.metadata["true_values"]["behavior"]),
           "candidates": [{"name": c.name, "true_train": truth(c)[0], "true": truth(a)[0], "select": s, "test": t}
                          for c, a, s, t in zip(planned, again, chosen_on, decided_on, strict=True)]}
    if folds:
        row["cross_fitted"], done = {}, {}
        for chooser in CROSS_FITTED:
            i = choose(chosen_on, chooser)
            if i not in done:
                done[i] = {"candidate": planned[i].name, "folds": folds,
                           **cross_fitted(ds, parts, planned[i].options, folds, support, truth, seed)}
            row["cross_fitted"][chooser] = done[i]
    return {**row, "seconds": time.perf_counter() - t0}


def cross_fitted(ds, parts: dict, options: dict, folds: int, support, truth, seed: int) -> dict:
    """The table at `options` planned on everything but each fold of the test part and estimated on
    that fold: the mixture's true value, its estimate, two-sided 95 % interval and gain quantiles."""
    import dataclasses

    from tether import pipeline
    from tether.ope.evaluate import evaluate

    spend = dataclasses.replace(pipeline.BUDGETS["standard"], grid={"tabular": [("spibb", options)]})
    rest = np.concatenate([parts["train"], parts["select"]])
    fold = np.random.default_rng([seed, 23]).permutation(len(parts["test"])) % folds
    values, gains, true, points = [], [], [], []
    for k in range(folds):
        planned_on = ds.select_episodes(np.sort(np.concatenate([rest, parts["test"][fold != k]])))
        held = ds.select_episodes(np.sort(parts["test"][fold == k]))
        (table,), _ = pipeline.table_candidates(planned_on, spend, lambda _: None)
        ev = evaluate([table.ope_policy()], held, ["model"], bootstrap=400, seed=seed + k, behavior=support(held),
                      model_fallback=planned_on, model_unseen="worst")
        e = ev.policies[0].estimates["model"]
        values.append(e.samples)
        gains.append(e.samples - ev.behavior.samples)
        points.append((e.value, ev.behavior.value, e.details.get("fallback_visits")))
        true.append(truth(table)[0])
    v, g = np.mean(values, axis=0), np.mean(gains, axis=0)  # the mixture draws each table with 1/K
    value = float(np.mean([p[0] for p in points]))
    return {"true": float(np.mean(true)), "members_true": true, "value": value,
            "lower": float(np.nanquantile(v, 0.025)), "upper": float(np.nanquantile(v, 0.975)),
            "gain": value - float(np.mean([p[1] for p in points])), "lo95": float(np.nanquantile(g, 0.025)),
            "lo90": float(np.nanquantile(g, 0.05)), "fallback_visits": [p[2] for p in points]}


def choose(select: list[dict], chooser: str) -> int:
    """The index of the candidate a chooser picks from their selection-part numbers; `pessimistic`
    through fit's own pipeline.finalist (of those estimated to gain, the largest pessimistic value)."""
    if chooser == "pessimistic":
        from tether.pipeline import finalist

        return finalist([{"kind": "rl", "usable": True, "gain_lower_95": s["lo95"], **s} for s in select], "rl")
    return max(range(len(select)), key=lambda j: select[j][CHOOSERS[chooser]])


def outcome(row: dict, chooser: str | None, test: str) -> dict:
    """What a rule recommends on one log: the chosen N∧ (chooser None: N∧ = 10), deployed or not,
    its true value, and whether the reported interval covers it."""
    cands = row["candidates"]
    c = (next(c for c in cands if c["name"] == "spibb-n_wedge10") if chooser is None else
         cands[choose([c["select"] for c in cands], chooser)])
    deploy = c["test"][TESTS[test]] > 0
    true = c["true"] if deploy else row["behaviour_true"]
    return {"choice": c["name"], "deploy": deploy, "true": true,
            "covers": (not deploy) or c["test"]["lower"] <= true <= c["test"]["upper"]}


def rules(rows: list[dict]) -> list[dict]:
    out = []
    for chooser in [*CHOOSERS, None]:
        for test in TESTS:
            got = [outcome(r, chooser, test) for r in rows]
            true = np.array([g["true"] for g in got])
            out.append({"chooser": chooser or "fixed N∧ = 10", "test": test, "mean_true": float(true.mean()),
                        "min_true": float(true.min()), "deploys": sum(g["deploy"] for g in got),
                        "covers": sum(g["covers"] for g in got), "seeds": len(got),
                        "never_harm": bool(np.all(true >= np.array([r["behaviour_true"] for r in rows]) - 1e-12)),
                        "per_seed": [round(g["true"], 4) for g in got]})
    pairs = [(c, t) for c in CROSS_FITTED for t in TESTS] if all("cross_fitted" in r for r in rows) else []
    for chooser, test in pairs:
        got = [r["cross_fitted"][chooser] for r in rows]
        deploy = [g[TESTS[test]] > 0 for g in got]
        true = np.array([g["true"] if d else r["behaviour_true"] for g, d, r in zip(got, deploy, rows, strict=True)])
        out.append({"chooser": f"{chooser}, then {got[0]['folds']} folds cross-fitted", "test": test,
                    "mean_true": float(true.mean()), "min_true": float(true.min()), "deploys": sum(deploy),
                    "covers": sum((not d) or g["lower"] <= g["true"] <= g["upper"]
                                  for g, d in zip(got, deploy, strict=True)),
                    "seeds": len(got),
                    "never_harm": bool(np.all(true >= np.array([r["behaviour_true"] for r in rows]) - 1e-12)),
                    "per_seed": [round(float(v), 4) for v in true]})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--split", default=",".join(f"{x:g}" for x in SPLIT), help="train, select and test shares")
    p.add_argument("--folds", type=int, default=0, help="also replay the cross-fitted decision with K folds (0: not)")
    p.add_argument("--out", help="folder for results.json and results.md")
    a = p.parse_args()
    if a.folds < 0 or a.folds == 1:
        p.error(f"--folds must be 0 or at least 2, got {a.folds}")
    shares = tuple(float(x) for x in a.split.split(","))
    if len(shares) != 3 or abs(sum(shares) - 1) > 1e-9 or min(shares) <= 0:
        p.error(f"--split must be three positive shares summing to 1, got {a.split}")
    rows = []
    for s in range(a.first_seed, a.first_seed + a.seeds):
        rows.append(replay(s, shares, a.folds))
        print(f"log seed {s}: {rows[-1]['seconds']:.0f} s", flush=True)
    table = rules(rows)
    doc = record(a.out, f"benchmarks/fit_rules_sepsis.py --seeds {a.seeds} --first-seed {a.first_seed} "
                        f"--split {a.split}" + (f" --folds {a.folds}" if a.folds else ""), rows, lambda rs: {"rules": table})
    lines = [f"# tether fit's SPIBB path on ICU-Sepsis under other rules (split {a.split})", "",
             f"`{doc['command'] if doc else ''}` at {doc['commit'] if doc else '?'}, {doc['date'] if doc else ''}, "
             f"{doc['machine'] if doc else ''}; clinicians' logs of 20,000 patients, log seeds "
             f"{a.first_seed}–{a.first_seed + a.seeds - 1}. What is replayed and what is left out: the script's "
             "docstring.", "",
             "| chooser | test | mean true survival | lowest | deploys | intervals cover | per log seed |",
             "|---|---|---|---|---|---|---|"]
    for t in table:
        lines.append(f"| {t['chooser']} | {t['test']} | {t['mean_true']:.4f} | {t['min_true']:.4f} | "
                     f"{t['deploys']}/{t['seeds']} | {t['covers']}/{t['seeds']} | "
                     + " ".join(f"{v:.4f}" for v in t["per_seed"]) + " |")
    names = [c["name"] for c in rows[0]["candidates"]]
    lines += ["", "True survival of each N∧ (planned on the training part / on the training and selection parts), "
              "mean over the logs: " + "; ".join(
                  f"{n} {np.mean([r['candidates'][i]['true_train'] for r in rows]):.4f} / "
                  f"{np.mean([r['candidates'][i]['true'] for r in rows]):.4f}" for i, n in enumerate(names)) + ".", ""]
    text = "\n".join(lines)
    print(text)
    if a.out:
        from tether.atomic import atomic_write

        atomic_write(Path(a.out) / "results.md", text.encode())


if __name__ == "__main__":
    main()
