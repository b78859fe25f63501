"""tether against d3rlpy 2.8.1: the same IQL, CQL and TD3+BC on the same dataset, in one run.

For each algorithm, tether (this venv, `tether.engine.train` with keep_programs=False, as the
`tether train` command runs one run per process) and then d3rlpy (its own venv,
.venv-peers, through benchmarks/peers_d3rlpy.py) each train in a fresh subprocess for --steps
updates of batch 256 with 256×256 networks, one after the other, never at the same time. Reported
per side: steps/s as the median of the timed windows of --window updates after the first (the
warm-up: tether's jit compile, d3rlpy's first torch calls), peak RSS of the process at the end of
training (dataset load included), and the return of the greedy policy over --episodes rollouts in
the real gymnasium environment from env seeds --eval-seed, --eval-seed + 1, ... (the same seeds for
both), normalized by `tether.envs.suite.normalized_score` where the suite has reference returns.

d3rlpy's settings are derived from tether's effective config (`CONFIGS`), so a tether default that
changes moves both sides; every difference the two libraries leave is listed in the output.
tether's windows are timed at train()'s per-chunk progress hook: `tether.engine.progress_bar` is
replaced, in the tether worker only, by a recorder of when each chunk of --window updates ended
(the chunk's diagnostics probe and metric lines included, as in any train() call).

    python benchmarks/peers.py --dataset halfcheetah-medium-v0 --algos iql,cql,td3bc --steps 5000
    python benchmarks/peers.py --dataset .cache/peers/halfcheetah-random-100k.npz --env-id HalfCheetah-v5

Final scores need several training seeds: run once per --seed, then `--merge` the JSON results
(same dataset, steps, batch, networks and evaluation) into one table of the mean ± std over seeds
of each side's return, and the steps/s ratio of each seed:

    python benchmarks/peers.py --merge benchmarks/results/peers-10k-seed*.json --out benchmarks/results/peers-10k
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PEER_SCRIPT = Path(__file__).resolve().parent / "peers_d3rlpy.py"
ALGOS = ("iql", "cql", "td3bc")
# d3rlpy's torch runs single-threaded by default here: at torch's own default (2 threads on this
# 2-core machine) a smoke run under load average ~10 gave d3rlpy IQL 1.05 steps/s, and 60 updates
# with 2 threads did not finish in 5 minutes (also with OMP_WAIT_POLICY=PASSIVE) where 1 thread ran
# 20 steps/s. One thread is d3rlpy's better case on a shared machine; tether keeps XLA's default.
TARGET_RATIO = {"iql": 4.0, "cql": 3.0, "td3bc": 3.0}  # issue 4, point 5: tether / d3rlpy steps/s
D3RLPY_EPOCH = 10_000  # d3rlpy's default n_steps_per_epoch
EVAL_SEED = 1_000_000


def normalizer(env_id: str) -> str:
    from tether.envs import suite

    if not hasattr(suite, "normalized_score"):
        return "none: this tether has no tether.envs.suite.normalized_score"
    if suite.normalized_score(env_id, 0.0) is None:
        return f"none: tether.envs.suite has no reference returns for {env_id}"
    return "tether.envs.suite.normalized_score"

COMMON_DIFFERENCES = [
    "initial weights: Flax Dense (LeCun-normal kernels, zero biases) in tether, except IQL (below), "
    "torch nn.Linear (Kaiming-uniform kernels and uniform biases) in d3rlpy",
    "data: d3rlpy drops the last transition of every episode that ends by timeout (its episodes keep "
    "no final next observation); tether keeps it (final_observations)",
    "batches: both uniform over transitions; tether samples on the device inside the jitted scan, "
    "d3rlpy picks 256 transitions in Python per update (its fit() loop)",
    "per-update extras: tether computes its value metrics (Q at random and policy actions on 64 rows) "
    "each update and the diagnostics probe once per chunk; d3rlpy turns every loss into a Python "
    "float each update and keeps per-epoch loss lists",
    "threads: tether uses XLA's default CPU thread pool; d3rlpy's torch the intra-op threads reported "
    "(--torch-threads, default 1: torch's default of 2 threads collapsed under this machine's load)",
    "evaluation env: each side's own venv; d3rlpy 2.8.1 pins gymnasium 1.0.0 (versions and the "
    "fixed-action env check below say whether both step the same environment)",
]


# ------------------------------------------------------------------------ the configurations


def configs(algo: str, hidden: tuple[int, ...], gamma: float, batch_size: int,
            sets: dict[str, str] | None = None) -> dict:
    """tether's overrides (with the --set options of this algorithm), its effective config, and
    d3rlpy's arguments derived from it."""
    from tether import algos
    from tether.algos.core import OBS_STD_EPS

    overrides: dict = {"hidden": tuple(hidden), "gamma": gamma}
    if algo == "cql":
        overrides["alpha_learning_rate"] = 1e-4  # the authors' SAC temperature rate = policy rate
    cfg = algos.get(algo, "continuous").make_config({**overrides, **(sets or {})})
    overrides.update((k, getattr(cfg, k)) for k in sets or {})  # typed, as the worker passes them on
    base = {"batch_size": batch_size, "gamma": cfg.gamma, "tau": cfg.tau}
    if algo == "iql":
        peer = {**base, "n_critics": 2, "expectile": cfg.expectile, "weight_temp": cfg.beta,
                "max_weight": cfg.max_weight, "actor_learning_rate": cfg.learning_rate,
                "critic_learning_rate": cfg.learning_rate}
        differences = [
            "initial weights: the same distribution, torch.nn.Linear's (kernels and biases U(±1/√fan_in)), "
            "drawn by each side (tether weight_init=torch)" if cfg.weight_init == "torch" else
            f"initial weights: tether's IQL weight_init={cfg.weight_init} (orthogonal: kernels of gain √2 in "
            "every layer, the authors' code), d3rlpy torch.nn.Linear's default",
            "actor log std: tether clips a free parameter to [−5, 2] (initial 0); d3rlpy maps it "
            "through a sigmoid into [−5, 2] (initial −1.5)",
            "update order: tether takes one gradient of the Q, V and actor losses at once (Adam per "
            "parameter); d3rlpy steps Q and V first, then the actor with the updated V",
            "neither side applies the paper's cosine decay of the actor rate",
        ]
    elif algo == "cql":
        assert not cfg.lagrange and cfg.bc_steps == 0 and cfg.importance_sample and cfg.temperature == 1.0
        assert cfg.target_entropy is None  # −dim(A), as d3rlpy's temperature loss
        peer = {**base, "n_critics": cfg.num_critics, "actor_learning_rate": cfg.actor_learning_rate,
                "critic_learning_rate": cfg.critic_learning_rate,
                "temp_learning_rate": cfg.alpha_learning_rate, "initial_temperature": cfg.init_alpha,
                # α fixed: no dual step (rate 0), weight cql_alpha × exp(log 1); d3rlpy's
                # alpha_threshold then only shifts the loss by a constant
                "alpha_learning_rate": 0.0, "initial_alpha": 1.0, "conservative_weight": cfg.cql_alpha,
                "n_action_samples": cfg.num_samples, "soft_q_backup": False, "max_q_backup": False}
        differences = [
            "Bellman target: tether samples a′ ~ π(·|s′) as the authors' code does; d3rlpy backs up "
            "Q(s′, tanh(mean)) of the policy's mean (both without the entropy term)",
            "tether's temperature rate is set to 1e-4 to match d3rlpy's temp_learning_rate (tether's "
            "default is 3e-4)",
            "update order: tether one gradient of critic, actor and temperature losses; d3rlpy steps the "
            "critic, then actor and temperature",
            "neither side runs a behaviour-cloning warm start (tether bc_steps 0; d3rlpy has none)",
        ]
    elif algo == "td3bc":
        assert OBS_STD_EPS == 1e-3  # d3rlpy's StandardObservationScaler eps
        peer = {**base, "n_critics": 2, "actor_learning_rate": cfg.actor_learning_rate,
                "critic_learning_rate": cfg.critic_learning_rate,
                "target_smoothing_sigma": cfg.policy_noise, "target_smoothing_clip": cfg.noise_clip,
                "alpha": cfg.alpha, "update_actor_interval": cfg.policy_freq}
        differences = [
            "delayed actor: both compute the actor's gradient only on every 2nd update (tether in a "
            "lax.cond, a real branch for one seed); on the others tether evaluates the actor's "
            "objective on 64 rows, forward only, for its metrics",
            "observation statistics: the same mean and std (over the dataset's observations, + 1e-3) "
            "on both sides; d3rlpy gets them through StandardObservationScaler(mean=, std=)",
        ]
    else:
        raise SystemExit(f"unknown algorithm {algo!r}; choose from {', '.join(ALGOS)}")
    return {"tether_overrides": overrides, "tether_config": dataclasses.asdict(cfg), "d3rlpy": peer,
            "normalize_observations": bool(cfg.normalize_observations),
            "normalize_rewards": bool(getattr(cfg, "normalize_rewards", False)), "differences": differences}


# ------------------------------------------------------------------------ the tether worker


def tether_worker(a: argparse.Namespace) -> dict:
    from importlib.metadata import version

    if a.xla_cache:  # as the `tether` command does (tether.xla), in a folder of the orchestrator's
        from tether.xla import use_compilation_cache

        use_compilation_cache(a.xla_cache)
    import jax

    import tether
    import tether.engine.run as engine
    from tether.rollouts import evaluate

    t0 = time.perf_counter()
    ds = tether.load(a.dataset)
    marks: list[tuple[int, float]] = []

    class ChunkTimer:  # stands in for engine.progress_bar: when did each chunk end
        def __init__(self, *_):
            pass

        def __enter__(self):
            marks.append((0, time.perf_counter()))
            return lambda n: marks.append((marks[-1][0] + n, time.perf_counter()))

        def __exit__(self, *exc):
            return False

    engine.progress_bar = ChunkTimer
    overrides = json.loads(a.overrides)
    overrides["hidden"] = tuple(overrides["hidden"])
    t_train = time.perf_counter()
    run = engine.train(ds, a.algo, overrides, steps=a.steps, seed=a.seed, batch_size=a.batch_size,
                       chunk_size=a.window, progress=False, keep_programs=False)  # as `tether train`
    t_end = time.perf_counter()
    sys.path.insert(0, str(PEER_SCRIPT.parent))
    from peers_d3rlpy import (  # the same as the d3rlpy side's, run in this venv
        env_check,
        peak_rss_mb,
    )

    peak_mb = peak_rss_mb()  # before the rollouts
    windows = [(s1 - s0) / (t1 - t0_) for (s0, t0_), (s1, t1) in zip(marks[1:], marks[2:], strict=False)]
    returns = evaluate(run, a.env_id, episodes=a.episodes, seed=a.eval_seed).returns[0]

    return {
        "library": "tether", "algo": a.algo, "steps": run.step,
        "window_steps_per_s": windows,
        "steps_per_s": statistics.median(windows) if windows else None,
        "setup_s": t_train - t0, "fit_s": t_end - t_train,
        "first_window_s": marks[1][1] - marks[0][1] if len(marks) > 1 else None,
        "peak_rss_mb": peak_mb, "transitions": int(ds.num_steps),
        "returns": returns.tolist(), "env_check": env_check(a.env_id, a.eval_seed),
        "versions": {"tether": tether.__version__, "jax": jax.__version__, "flax": version("flax"),
                     "optax": version("optax"), "gymnasium": version("gymnasium"),
                     "mujoco": version("mujoco"), "numpy": np.__version__,
                     "jax_devices": [str(d) for d in jax.devices()]},
        "pid": os.getpid(),
    }


# ------------------------------------------------------------------------ the orchestrator


def write_peer_data(ds, path: Path) -> int:
    """observations/actions/rewards/terminals/timeouts for d3rlpy's MDPDataset. An episode that
    ends neither terminal nor timeout (cut where the file ends) becomes a timeout there, since
    d3rlpy finds episode ends only in those two columns. Returns how many were so marked."""
    ends = ds.episode_ends - 1  # last row of each episode
    timeouts = ds.timeouts.copy()
    open_end = ends[~(ds.terminals[ends] | ds.timeouts[ends])]
    timeouts[open_end] = True
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, observations=ds.observations, actions=ds.actions.astype(np.float32),
             rewards=ds.rewards, terminals=ds.terminals, timeouts=timeouts,
             action_low=np.asarray(ds.action_space.low, np.float32),
             action_high=np.asarray(ds.action_space.high, np.float32))
    os.replace(tmp, path)
    return int(open_end.size)


def run_worker(cmd: list[str], json_out: Path, what: str) -> dict:
    json_out.unlink(missing_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT)
    if proc.returncode != 0 or not json_out.is_file():
        raise SystemExit(f"{what} failed (exit {proc.returncode}); command: {' '.join(cmd)}")
    result = json.loads(json_out.read_text())
    result["process_wall_s"] = time.perf_counter() - t0
    return result


def score(env_id: str, returns: list[float]) -> dict:
    """Mean and std of the returns, and of their normalized scores where the suite has reference
    returns for env_id (None where it has none, or where this tether predates normalized_score)."""
    from tether.envs import suite

    r = np.asarray(returns, np.float64)
    normalize = getattr(suite, "normalized_score", None)  # NORMALIZER says in the output which held
    norm = normalize(env_id, r) if normalize else None
    return {"return_mean": float(r.mean()), "return_std": float(r.std()),
            "normalized_mean": None if norm is None else float(np.mean(norm)),
            "normalized_std": None if norm is None else float(np.std(norm))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="halfcheetah-medium-v0", help="a registered name or a file")
    p.add_argument("--env-id", default=None, help="default: the dataset's metadata env_id")
    p.add_argument("--algos", default=",".join(ALGOS))
    p.add_argument("--steps", type=int, default=5000, help="updates per side (speed and score)")
    p.add_argument("--window", type=int, default=1000, help="updates per timed window (tether's chunk)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    p.add_argument("--out", default="benchmarks/results/peers", help="writes OUT.json and OUT.md")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch.set_num_threads on the d3rlpy side (0: torch's default); see TORCH_THREADS")
    p.add_argument("--peer-python", default=str(ROOT / ".venv-peers" / "bin" / "python"))
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="ALGO.KEY=VALUE",
                   help="one tether option, e.g. --set iql.weight_init=torch (repeatable); d3rlpy's "
                        "arguments follow where they are derived from it, and the output lists the rest")
    p.add_argument("--xla-cache", metavar="DIR",
                   help="tether's worker uses DIR as its compilation cache, as the `tether` command uses "
                        "~/.cache/tether/xla: it runs once to fill a fresh DIR (its peak RSS kept as the "
                        "cold one) and again, measured, loading its programs from there")
    p.add_argument("--merge", nargs="+", metavar="FILE",
                   help="join runs of different --seed into one table of scores over seeds (no training)")
    p.add_argument("--worker", choices=["tether"], help=argparse.SUPPRESS)
    p.add_argument("--algo", help=argparse.SUPPRESS)
    p.add_argument("--overrides", help=argparse.SUPPRESS)
    p.add_argument("--json-out", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker == "tether":
        Path(a.json_out).write_text(json.dumps(tether_worker(a), indent=2))
        return
    if a.merge:
        merged = merge(a.merge)
        write_merged(merged, Path(a.out))
        return

    algos = [s for s in a.algos.split(",") if s]
    hidden = tuple(int(h) for h in a.hidden.split(","))
    from scores import fail, machine, parse_sets  # benchmarks/ is the script's folder
    from tether.errors import ConfigError

    sets = parse_sets(a.sets, algos)
    for algo, options in sets.items():  # bad options fail here in one line, before any training
        try:
            configs(algo, hidden, 0.99, a.batch_size, options)
        except ConfigError as e:
            fail(f"--set: {e}")
    if a.steps < 2 * a.window or a.steps % a.window:
        raise SystemExit(f"--steps ({a.steps}) must be a multiple of --window ({a.window}), at least two windows")
    epoch = min(a.steps, D3RLPY_EPOCH)
    if a.steps % epoch or epoch % a.window:
        raise SystemExit(f"--steps above {D3RLPY_EPOCH} must be a multiple of it (d3rlpy's epoch), "
                         f"and --window must divide {epoch}")
    if not Path(a.peer_python).is_file():
        raise SystemExit(f"no d3rlpy venv at {a.peer_python}: `make bench-peers` builds .venv-peers")

    import tether
    from tether.algos.core import reward_scale
    from tether.data.dataset import fingerprint

    load_before = os.getloadavg()
    t_start = time.perf_counter()
    ds = tether.load(a.dataset)  # generates and caches a registered set once, before the workers
    env_id = a.env_id or ds.metadata.get("env_id")
    if not env_id:
        raise SystemExit(f"{a.dataset} names no env_id in its metadata: pass --env-id")
    gamma = float(ds.metadata.get("gamma", 0.99))
    work = ROOT / ".cache" / "peers"
    data_file = work / f"{fingerprint(ds)[:16]}.npz"
    marked = write_peer_data(ds, data_file)
    obs = np.asarray(ds.observations, np.float64)
    scaler = {"mean": obs.mean(0).tolist(), "std": obs.std(0).tolist()}  # d3rlpy adds its eps 1e-3
    print(f"dataset {a.dataset}: {ds.num_steps} steps, {ds.num_episodes} episodes "
          f"({int(ds.timeouts.sum())} timeouts, {int(ds.terminals.sum())} terminals); env {env_id}; "
          f"load average {load_before[0]:.2f}", flush=True)

    results: list[dict] = []
    doc = {
        "machine": machine(), "dataset": a.dataset, "env_id": env_id, "gamma": gamma,
        "dataset_steps": ds.num_steps, "dataset_episodes": ds.num_episodes,
        "behaviour_return": float(ds.episode_returns.mean()),
        "behaviour_normalized": score(env_id, ds.episode_returns.tolist())["normalized_mean"],
        "open_episode_ends_marked_timeout": marked, "normalizer": normalizer(env_id),
        "torch_threads_option": a.torch_threads,
        "steps": a.steps, "window": a.window, "batch_size": a.batch_size, "hidden": list(hidden),
        "seed": a.seed, "eval_episodes": a.episodes, "eval_seed": a.eval_seed,
        "algos": algos, "sets": sets or None, "load_average_before": load_before,
        "xla_cache": bool(a.xla_cache),
        "common_differences": COMMON_DIFFERENCES,
        "results": results,
    }
    for algo in algos:
        cfg = configs(algo, hidden, gamma, a.batch_size, sets.get(algo))
        common = ["--algo", algo, "--steps", str(a.steps), "--window", str(a.window), "--seed", str(a.seed),
                  "--env-id", env_id, "--episodes", str(a.episodes), "--eval-seed", str(a.eval_seed)]
        load0 = os.getloadavg()
        t_json = work / f"{algo}-tether.json"
        t_cmd = [sys.executable, __file__, "--worker", "tether", "--dataset", a.dataset, "--batch-size",
                 str(a.batch_size), "--overrides", json.dumps(cfg["tether_overrides"]), "--json-out", str(t_json),
                 *common]
        cold = None
        if a.xla_cache:
            cache = Path(a.xla_cache) / algo
            if cache.exists():
                shutil.rmtree(cache)
            t_cmd += ["--xla-cache", str(cache)]
            cold = run_worker(t_cmd, t_json, f"tether {algo} (filling the compilation cache)")
        mine = run_worker(t_cmd, t_json, f"tether {algo}")
        if cold is not None:
            mine.update(cold_peak_rss_mb=cold["peak_rss_mb"], cold_steps_per_s=cold["steps_per_s"])
        load1 = os.getloadavg()
        d_json = work / f"{algo}-d3rlpy.json"
        peer_cmd = [a.peer_python, str(PEER_SCRIPT), "--data", str(data_file), "--config", json.dumps(cfg["d3rlpy"]),
                    "--torch-threads", str(a.torch_threads),
                    "--hidden", ",".join(map(str, hidden)), "--json-out", str(d_json), *common]
        if cfg["normalize_observations"]:
            peer_cmd += ["--scaler", json.dumps(scaler)]
        if cfg["normalize_rewards"]:  # IQL's 1000 / return range, the factor tether's run uses
            peer_cmd += ["--reward-scale", repr(reward_scale(ds))]
        peer = run_worker(peer_cmd, d_json, f"d3rlpy {algo}")
        load2 = os.getloadavg()
        for side in (mine, peer):
            side.update(score(env_id, side["returns"]))
        ratio = (mine["steps_per_s"] / peer["steps_per_s"]
                 if mine["steps_per_s"] and peer["steps_per_s"] else None)
        entry = {"algo": algo, "tether": mine, "d3rlpy": peer, "ratio": ratio,
                 "target_ratio": TARGET_RATIO[algo], "config": cfg,
                 "load_average": {"before": load0, "between": load1, "after": load2}}
        results.append(entry)
        print(f"{algo}: tether {mine['steps_per_s']:.1f} steps/s, d3rlpy {peer['steps_per_s']:.1f} steps/s, "
              f"ratio {ratio:.2f} (target ≥ {TARGET_RATIO[algo]:g}); return {mine['return_mean']:.1f} vs "
              f"{peer['return_mean']:.1f}; peak RSS {mine['peak_rss_mb']:.0f} vs {peer['peak_rss_mb']:.0f} MB; "
              f"load {load0[0]:.2f} → {load2[0]:.2f}", flush=True)
        # after every algorithm, so a run stopped part-way keeps (and says) what it finished
        doc.update(load_average_after=os.getloadavg(), minutes=(time.perf_counter() - t_start) / 60)
        write(doc, Path(a.out), final=len(results) == len(algos))


# ------------------------------------------------------------------------ the report


def fmt(x, spec=".1f", none="n/a") -> str:
    return none if x is None else format(x, spec)


def markdown(doc: dict) -> str:
    la, lb = doc["load_average_before"], doc["load_average_after"]
    res = doc["results"]
    v_t = res[0]["tether"]["versions"] if res else {}
    v_d = res[0]["d3rlpy"]["versions"] if res else {}
    done = [r["algo"] for r in res]
    missing = [x for x in doc["algos"] if x not in done]
    lines = [
        "# tether against d3rlpy",
        "",
        *([f"**Partial: {', '.join(done) or 'nothing'} finished; {', '.join(missing)} not run to the end.**",
           ""] if missing else []),
        f"Dataset `{doc['dataset']}` ({doc['dataset_steps']:,} steps, {doc['dataset_episodes']} episodes, "
        f"behaviour return {doc['behaviour_return']:.1f}, normalized {fmt(doc['behaviour_normalized'])}), "
        f"env `{doc['env_id']}`, γ {doc['gamma']}. {doc['steps']:,} updates per side, batch "
        f"{doc['batch_size']}, hidden {'×'.join(map(str, doc['hidden']))}, seed {doc['seed']}; steps/s = median "
        f"of the {doc['steps'] // doc['window'] - 1} windows of {doc['window']} updates after the first "
        f"(warm-up). Return: mean ± std over {doc['eval_episodes']} episodes of the greedy policy from env "
        f"seeds {doc['eval_seed']:,} on (the same for both), one training seed. Normalized scores: "
        f"{doc['normalizer']}.",
        "",
        f"Machine: {doc['machine']}; load average (1/5/15 min) {la[0]:.2f}/{la[1]:.2f}/{la[2]:.2f} before, "
        f"{lb[0]:.2f}/{lb[1]:.2f}/{lb[2]:.2f} after; total {doc['minutes']:.1f} min. "
        f"tether {v_t.get('tether')} (jax {v_t.get('jax')}, flax {v_t.get('flax')}, optax {v_t.get('optax')}, "
        f"gymnasium {v_t.get('gymnasium')}, mujoco {v_t.get('mujoco')}); d3rlpy {v_d.get('d3rlpy')} (torch "
        f"{v_d.get('torch')}, {v_d.get('torch_threads')} threads, gymnasium {v_d.get('gymnasium')}, "
        f"mujoco {v_d.get('mujoco')}).",
        "",
        *(["tether's worker ran twice per algorithm with a fresh compilation cache (`--xla-cache`), as the "
           "`tether` command keeps one: the first run compiled and filled it (its peak RSS is the cold one), "
           "the second, measured, loaded its programs from it.", ""] if doc.get("xla_cache") else []),
        "| algorithm | tether steps/s | d3rlpy steps/s | tether / d3rlpy | target | peak RSS tether / d3rlpy (MB) "
        "| return tether | return d3rlpy | normalized tether / d3rlpy | load avg during |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res:
        t, d = r["tether"], r["d3rlpy"]
        met = "met" if r["ratio"] is not None and r["ratio"] >= r["target_ratio"] else "not met"
        lb_ = r["load_average"]
        lines.append(
            f"| `{r['algo']}` | {fmt(t['steps_per_s'])} | {fmt(d['steps_per_s'])} | {fmt(r['ratio'], '.2f')} "
            f"| ≥ {r['target_ratio']:g} ({met}) | {t['peak_rss_mb']:.0f} / {d['peak_rss_mb']:.0f}"
            + (f" (cold cache: {t['cold_peak_rss_mb']:.0f})" if t.get("cold_peak_rss_mb") else "") + " "
            f"| {t['return_mean']:.1f} ± {t['return_std']:.1f} | {d['return_mean']:.1f} ± {d['return_std']:.1f} "
            f"| {fmt(t['normalized_mean'])} / {fmt(d['normalized_mean'])} "
            f"| {lb_['before'][0]:.2f} → {lb_['between'][0]:.2f} → {lb_['after'][0]:.2f} |")
    lines += ["", "Timed windows (steps/s) and wall times:", ""]
    for r in res:
        for side in ("tether", "d3rlpy"):
            s = r[side]
            ws = ", ".join(f"{w:.1f}" for w in s["window_steps_per_s"])
            lines.append(f"- `{r['algo']}` {side}: [{ws}]; first window {fmt(s['first_window_s'])} s, "
                         f"setup {s['setup_s']:.1f} s, training {s['fit_s']:.1f} s, process "
                         f"{s['process_wall_s']:.1f} s; {s['transitions']:,} transitions")
    checks = {(r[side]["env_check"]["return"], r[side]["env_check"]["obs_sha256"]) for r in res
              for side in ("tether", "d3rlpy")}
    lines += ["", f"Env check (1000 fixed uniform actions from reset(seed={doc['eval_seed']}), return and "
              f"observation digest, each venv): {'identical on both sides' if len(checks) == 1 else 'DIFFERENT: ' + repr(sorted(checks))}.",
              "", "Differences the two libraries leave, every algorithm:", ""]
    lines += [f"- {d}" for d in doc["common_differences"]]
    if doc["open_episode_ends_marked_timeout"]:
        lines.append(f"- {doc['open_episode_ends_marked_timeout']} episodes ending neither terminal nor "
                     "timeout were marked timeout for d3rlpy (it finds episode ends only there)")
    for r in res:
        lines += ["", f"`{r['algo']}`: tether overrides `{json.dumps(r['config']['tether_overrides'])}`; "
                  f"d3rlpy `{json.dumps(r['config']['d3rlpy'])}`"
                  + ("; observations standardised on both sides" if r["config"]["normalize_observations"] else "")
                  + ("; rewards × 1000 / return range on both sides" if r["config"].get("normalize_rewards") else ""),
                  ""]
        lines += [f"- {d}" for d in r["config"]["differences"]]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------ seeds merged

# what runs must share to be seeds of one comparison
SAME = ("dataset", "env_id", "steps", "batch_size", "hidden", "eval_episodes", "eval_seed", "sets")


def merge(files: list[str]) -> dict:
    """Runs of different training seeds as one comparison: per algorithm and side, each seed's
    mean return over its episodes, then the mean ± std of those over seeds."""
    from scores import fail
    from tether.envs import suite

    docs = [json.loads(Path(f).read_text()) for f in files]
    for f, d in zip(files[1:], docs[1:], strict=True):
        diff = [k for k in SAME if d.get(k) != docs[0].get(k)]  # runs before --set have no "sets"
        if diff:
            fail(f"{f} differs from {files[0]} in {', '.join(diff)}; only runs that differ in --seed merge")
    env_id = docs[0]["env_id"]
    normalize = getattr(suite, "normalized_score", None)
    rows = {}
    for d in docs:
        for r in d["results"]:
            row = rows.setdefault(r["algo"], {"seeds": [], "tether": [], "d3rlpy": [], "ratio": [],
                                              "target_ratio": r["target_ratio"]})
            if d["seed"] in row["seeds"]:
                fail(f"seed {d['seed']} of {r['algo']} is in two files")
            row["seeds"].append(d["seed"])
            row["ratio"].append(r["ratio"])
            for side in ("tether", "d3rlpy"):
                row[side].append(float(np.mean(r[side]["returns"])))
    for row in rows.values():
        for side in ("tether", "d3rlpy"):
            seeds = np.asarray(row[side])
            norm = normalize(env_id, seeds) if normalize else None
            row[f"{side}_summary"] = {
                "return_mean": float(seeds.mean()), "return_std": float(seeds.std()),
                "normalized_mean": None if norm is None else float(np.mean(norm)),
                "normalized_std": None if norm is None else float(np.std(norm))}
    keep = {k: docs[0].get(k) for k in (*SAME, "machine", "behaviour_return", "behaviour_normalized", "normalizer")}
    return {**keep, "merged_from": [str(f) for f in files], "loads": [d["load_average_before"][0] for d in docs],
            "minutes": sum(d["minutes"] for d in docs), "algos": rows}


def merged_markdown(doc: dict) -> str:
    lines = [
        "# tether against d3rlpy, over training seeds",
        "",
        f"Dataset `{doc['dataset']}` (behaviour return {doc['behaviour_return']:.1f}, normalized "
        f"{fmt(doc['behaviour_normalized'])}), env `{doc['env_id']}`. {doc['steps']:,} updates per side, batch "
        f"{doc['batch_size']}, hidden {'×'.join(map(str, doc['hidden']))}. Each seed's return is its mean over "
        f"{doc['eval_episodes']} episodes of the greedy policy from env seeds {doc['eval_seed']:,} on (the same "
        f"for both sides); the table gives the mean ± std of those over the training seeds, normalized by "
        f"{doc['normalizer']}. Machine: {doc['machine']}; {doc['minutes']:.0f} min in all; load average at each "
        f"run's start {', '.join(f'{x:.1f}' for x in doc['loads'])} (the steps/s ratios are per seed and "
        f"come from these loads).",
        *([f"tether's options changed by --set: `{json.dumps(doc['sets'])}`."] if doc.get("sets") else []),
        "",
        "| algorithm | seeds | return tether | return d3rlpy | normalized tether / d3rlpy | tether ≥ d3rlpy | steps/s ratio per seed |",
        "|---|---|---|---|---|---|---|",
    ]
    for algo, r in doc["algos"].items():
        t, d = r["tether_summary"], r["d3rlpy_summary"]
        verdict = "yes" if t["return_mean"] >= d["return_mean"] else "no"
        lines.append(
            f"| `{algo}` | {', '.join(map(str, r['seeds']))} | {t['return_mean']:.1f} ± {t['return_std']:.1f} "
            f"| {d['return_mean']:.1f} ± {d['return_std']:.1f} | {fmt(t['normalized_mean'])} / "
            f"{fmt(d['normalized_mean'])} | {verdict} | {', '.join(fmt(x, '.2f') for x in r['ratio'])} |")
    lines += ["", "Per seed (tether / d3rlpy return):", ""]
    for algo, r in doc["algos"].items():
        pairs = "; ".join(f"seed {s}: {a:.1f} / {b:.1f}" for s, a, b in zip(r["seeds"], r["tether"], r["d3rlpy"], strict=True))
        lines.append(f"- `{algo}`: {pairs}")
    lines += ["", "Sources: " + ", ".join(f"`{f}`" for f in doc["merged_from"]) + "."]
    return "\n".join(lines) + "\n"


def write_merged(doc: dict, out: Path) -> None:
    from tether.atomic import atomic_write

    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out.with_suffix(".json"), json.dumps(doc, indent=2).encode())
    text = merged_markdown(doc)
    atomic_write(out.with_suffix(".md"), text.encode())
    print(text)


def write(doc: dict, out: Path, final: bool) -> None:
    from tether.atomic import atomic_write

    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out.with_suffix(".json"), json.dumps(doc, indent=2).encode())
    text = markdown(doc)
    atomic_write(out.with_suffix(".md"), text.encode())
    if final:
        print(text)


if __name__ == "__main__":
    main()
