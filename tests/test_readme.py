"""The README as a person meets it: its two quickstarts run as written, its links and the docs'
links resolve, and docs/cli.md is what tools/cli_docs.py generates from the CLI today."""

import re
import shlex
from pathlib import Path

import pytest
from click.testing import CliRunner

from helpers import load_script
from tether.cli import cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def quickstart(kind: str) -> str:
    """The fenced block that follows `<!-- quickstart: KIND -->` in the README."""
    text = README.read_text(encoding="utf-8")
    marker = f"<!-- quickstart: {kind} -->"
    assert text.count(marker) == 1, f"README.md needs exactly one {marker}"
    after = text.split(marker, 1)[1].lstrip("\n")
    match = re.match(r"```[a-z]*\n(.*?)\n```", after, re.S)
    assert match, f"{marker} must be followed by a fenced code block"
    return match.group(1)


def cli_docs():
    return load_script(ROOT / "tools" / "cli_docs.py")


@pytest.fixture(scope="module")
def shared_compilation_cache(tmp_path_factory):
    """Both quickstarts compile the same programs (same data, networks and sizes). A persistent
    compilation cache lets the second reuse what the first compiled: the test tier's own
    (conftest.py), or, where that is off, one for this module only, the settings restored afterwards."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    if jax.config.jax_compilation_cache_dir:
        yield
        return
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    jax.config.update(keys[0], str(tmp_path_factory.mktemp("jax-cache")))
    jax.config.update(keys[1], 0.0)
    jax.config.update(keys[2], 0)
    compilation_cache.reset_cache()  # the cache's use is decided once per process otherwise
    yield
    for k, v in old.items():
        jax.config.update(k, v)
    compilation_cache.reset_cache()


def test_cli_quickstart_runs(shared_compilation_cache, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    commands = [line.split("#", 1)[0].strip() for line in quickstart("cli").splitlines()]
    commands = [c for c in commands if c]
    assert len(commands) >= 4
    for command in commands:
        args = shlex.split(command)
        assert args[0] == "tether", command
        result = runner.invoke(cli, args[1:], catch_exceptions=False)
        assert result.exit_code == 0, f"{command}\n{result.output}"
    assert (tmp_path / "runs" / "cql" / "params.msgpack").is_file()
    assert (tmp_path / "cql.npz").is_file()


def test_python_quickstart_runs(shared_compilation_cache, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(quickstart("python"), "README.md (quickstart: python)", "exec"), namespace)
    assert namespace["rec"].reason
    assert (tmp_path / "runs" / "bc" / "params.msgpack").is_file()
    assert (tmp_path / "cql.npz").is_file()


def test_readme_is_a_first_hour():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    assert "make demo" in text and "make test" in text
    assert "`make test` is the test command" in text


def test_cli_reference_is_current(tmp_path, capsys):
    docs = cli_docs()
    current = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert current == docs.render(), "docs/cli.md is stale: python tools/cli_docs.py > docs/cli.md"
    stale = tmp_path / "cli.md"
    stale.write_text(current + "\nedited by hand\n", encoding="utf-8")
    assert docs.main(["--check", str(stale)]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert docs.main(["--check", str(ROOT / "docs" / "cli.md")]) == 0


def anchors(page: Path) -> set[str]:
    """The heading anchors of a markdown page, as GitHub makes them."""
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.+)$", text, re.M)}


def test_relative_links_resolve():
    pages = [README, ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md")),
             ROOT / "benchmarks" / "results" / "README.md"]
    missing = []
    for page in pages:
        for target in LINK.findall(page.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            path = (page.parent / file).resolve() if file else page
            if not path.exists():
                missing.append(f"{page.relative_to(ROOT)} -> {target}")
            elif anchor and path.suffix == ".md" and anchor not in anchors(path):
                missing.append(f"{page.relative_to(ROOT)} -> {target} (no such heading)")
    assert not missing, "links to files or headings that do not exist:\n" + "\n".join(missing)
