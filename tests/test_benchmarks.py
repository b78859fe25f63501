"""The benchmark scripts' own input handling and merging (no training): bad options fail in one
line with exit code 2, and peers.py --merge turns runs of several seeds into one score table."""

import contextlib
import io
import json
import sys
from pathlib import Path

import pytest

from helpers import Result, load_script

ROOT = Path(__file__).resolve().parent.parent
SCORES = ROOT / "benchmarks" / "scores.py"
PEERS = ROOT / "benchmarks" / "peers.py"


def run(script: Path, *args: str) -> Result:
    """`python SCRIPT ARGS...`, in-process: the script's main() with that argv, stdout, stderr and
    exit code."""
    module = load_script(script)
    out, err = io.StringIO(), io.StringIO()
    code, argv, path = 0, sys.argv, list(sys.path)
    sys.argv = [str(script), *args]
    sys.path.insert(0, str(script.parent))  # as `python SCRIPT` puts the script's folder first
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            module.main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv, sys.path[:] = argv, path
    return Result([str(script), *args], code, out.getvalue(), err.getvalue())


@pytest.mark.parametrize("item, says", [
    ("rebrac.actor_bc=0.01", "rebrac has no option actor_bc"),
    ("bc.hidden=8", "names 'bc', which is not in --algos"),
    ("rebrac.actor_bc_coef=abc", "actor_bc_coef must be a finite number >= 0, got 'abc'"),
    ("rebrac", "expects ALGO.KEY=VALUE"),
])
def test_scores_set_refuses_bad_options_before_training(tmp_path, item, says):
    p = run(SCORES, "--kind", "continuous", "--algos", "rebrac", "--set", item, "--out", str(tmp_path / "x"))
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0] and "Traceback" not in p.stderr
    assert not list(tmp_path.iterdir())  # nothing written


def peers_doc(seed: int, tether: list[float], d3rlpy: list[float], steps: int = 1000) -> dict:
    return {
        "dataset": "halfcheetah-medium-expert-v0", "env_id": "HalfCheetah-v5", "steps": steps,
        "batch_size": 256, "hidden": [256, 256], "eval_episodes": len(tether), "eval_seed": 1_000_000,
        "machine": "test", "behaviour_return": 2681.7, "behaviour_normalized": 64.8,
        "normalizer": "tether.envs.suite.normalized_score", "load_average_before": [1.0, 1.0, 1.0],
        "minutes": 1.0, "seed": seed,
        "results": [{"algo": "iql", "target_ratio": 4.0, "ratio": 4.0 + seed,
                     "tether": {"returns": tether}, "d3rlpy": {"returns": d3rlpy}}],
    }


def test_peers_merge_scores_over_seeds(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(peers_doc(0, [1000.0, 3000.0], [1500.0, 1500.0])))
    b.write_text(json.dumps(peers_doc(1, [4000.0, 4000.0], [2000.0, 3000.0])))
    p = run(PEERS, "--merge", str(a), str(b), "--out", str(tmp_path / "m"))
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "m.json").read_text())
    row = doc["algos"]["iql"]
    assert row["seeds"] == [0, 1] and row["tether"] == [2000.0, 4000.0] and row["d3rlpy"] == [1500.0, 2500.0]
    assert row["tether_summary"]["return_mean"] == 3000.0 and row["tether_summary"]["return_std"] == 1000.0
    md = (tmp_path / "m.md").read_text()
    assert "| `iql` | 0, 1 | 3000.0 ± 1000.0 | 2000.0 ± 500.0 |" in md and "| yes |" in md


def test_peers_merge_refuses_runs_that_differ_in_more_than_the_seed(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(peers_doc(0, [1.0], [1.0])))
    b.write_text(json.dumps(peers_doc(1, [1.0], [1.0], steps=2000)))
    p = run(PEERS, "--merge", str(a), str(b), "--out", str(tmp_path / "m"))
    assert p.returncode == 2 and "differs from" in p.stderr and "steps" in p.stderr
    assert not (tmp_path / "m.json").exists()
    b.write_text(json.dumps(peers_doc(0, [1.0], [1.0])))  # the same seed twice
    p = run(PEERS, "--merge", str(a), str(b), "--out", str(tmp_path / "m"))
    assert p.returncode == 2 and "peers.py: error: seed 0 of iql is in two files" in p.stderr
    b.write_text(json.dumps({**peers_doc(1, [1.0], [1.0]), "sets": {"iql": {"weight_init": "torch"}}}))
    p = run(PEERS, "--merge", str(a), str(b), "--out", str(tmp_path / "m"))  # a has no "sets" (older runs)
    assert p.returncode == 2 and "differs from" in p.stderr and "sets" in p.stderr


def test_throughput_counts_an_update_as_its_matmuls():
    """throughput.py's FLOP count of one update is the networks' real work: for discrete BC (MLP
    8 → 256 → 256 → 4, batch 256) the forward and backward matmuls, 2·B·(2·8·256 + 3·256·256 +
    3·256·4) (the first layer needs no input gradient), plus a little elementwise work."""
    throughput = load_script(ROOT / "benchmarks" / "throughput.py")
    from tether import algos
    from tether.algos.core import Spec
    from tether.engine import DeviceData

    ds = throughput.synthetic_discrete(8, 4, 1000)
    algo = algos.get("bc", "discrete")
    flops = throughput.update_flops(algo, algo.make_config({}), Spec(8, ds.action_space),
                                    DeviceData.from_dataset(ds), 256)
    matmuls = 2 * 256 * (2 * 8 * 256 + 3 * 256 * 256 + 3 * 256 * 4)
    assert matmuls <= flops <= 1.05 * matmuls, (flops, matmuls)
