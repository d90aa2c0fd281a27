"""The documentation's generated tables match the code; the docs stand alone (every citation resolves inside
the repository) and speak of the software, never of how the repository was made."""

import re
import subprocess
from pathlib import Path

import pytest

from maxentdp import config, docs_tables

README = Path(__file__).resolve().parent.parent / "README.md"


def test_table_lists_every_option_and_preset_value():
    table = docs_tables.options_table()
    # paper, lite, lite-exact, crossq, fast, accepts, resume
    assert "| `--qne-candidates` | 500 | 32 | 32 | 32 | 32 | integer ≥ 1 |  |" in table
    assert "| `--logprob-samples` | 50 | 2 | 2 | 2 | 4 |" in table
    assert "| `--diffusion-steps` | 20 |  | 10 |  |  | integer ≥ 1 |  |" in table
    rule = (
        "| `--logprob-rule` | paper | midpoint | exact | midpoint |  | paper, midpoint, exact; "
        "'exact' needs a deterministic --sampler (ddim, heun or dpm2m) |"
    )
    assert rule + "  |" in table
    assert "| `--critic-hidden` | 256,256 |  |  | 1024,1024 |  | comma-separated integers ≥ 1 |  |" in table
    assert "| `--eval-episodes` | 10 |  |  |  | 5 | integer ≥ 0 | yes |" in table
    start = "| `--start-steps` | 10000 | 5000 | 5000 | 5000 | 1000 | integer ≥ 0; < --steps; 0 or ≥ --batch-size |  |"
    assert start in table
    rows = [line for line in table.splitlines() if line.startswith("| `--")]
    assert [r.split("`")[1] for r in rows] == [o.flag for g in config.GROUPS for o in config.options() if o.group == g]
    assert len(rows) == len(docs_tables.Config.__dataclass_fields__)
    # one table per --help group, in that order; every row as many cells as its header
    assert re.findall(r"^### (.+)$", table, flags=re.M) == [g[0].upper() + g[1:] for g in config.GROUPS]
    for line in table.splitlines():
        if line.startswith("|"):
            assert len(re.split(r"(?<!\\)\|", line)) == 11, line
    resume = {r.split("`")[1] for r in rows if r.split(" | ")[-2] == "yes"}
    assert resume == {"--" + n.replace("_", "-") for n in config.RESUME_SAFE} and "--steps" in resume


def test_generated_tables_are_current():
    # docs/configuration.md holds the options table generated from the declarations, docs/metrics.md the table
    # generated from the update's metric names and the trainer's columns; a stale copy (an option or a metric
    # added, removed or renamed in the code) fails here
    names = {g[0] for g in docs_tables.GENERATED}
    assert {"docs/configuration.md", "docs/metrics.md"} <= names
    for name, begin, end, make in docs_tables.GENERATED:
        text = (ROOT / name).read_text()
        assert text.count(begin) == 1 and text.count(end) == 1, f"{name} lacks its generated section {begin}"
        current = text[text.index(begin) : text.index(end) + len(end)]
        assert current == make(), f"{name}'s generated table is stale: run `python -m maxentdp.docs_tables --write`"


def test_metrics_table_lists_the_columns_a_run_writes():
    from maxentdp.config import make_config
    from maxentdp.learner import Learner
    from maxentdp.metric_names import metric_columns

    rows = dict(docs_tables.metric_rows())
    cfg = make_config("fast", auto_alpha=True, rnd=True, ucb_coef=0.1, sampler="ddim", logprob_rule="exact")
    header = metric_columns(Learner(cfg, 3, 2))
    assert list(rows)[: len(header)] == header  # every column, in metrics.csv's order
    assert rows["train/critic_loss"] == rows["train/episodes"] == rows["eval/return_mean"] == "always"
    assert rows["temperature/alpha_loss"] == "with `--auto-alpha`" and rows["explore/rnd_loss"] == "with `--rnd`"
    assert rows["explore/q_std"] == "with `--ucb-coef` > 0" and rows["perf/update_share"] == "TensorBoard only"
    assert rows["train/clipped_next"] == "with `--logprob-rule exact`"
    # a metric without a meaning (or a meaning without a metric) is refused, not rendered as a blank cell
    from maxentdp.metric_names import METRIC_MEANINGS

    try:
        METRIC_MEANINGS["train/made_up"] = "nothing"
        with pytest.raises(ValueError, match="train/made_up"):
            docs_tables.metrics_table()
    finally:
        del METRIC_MEANINGS["train/made_up"]
    # a metric a policy does not have is said to belong to the others
    assert rows["train/qne_weight_max"] == "with `--algo maxentdp`"


def test_generated_sections_are_rewritten_in_place(tmp_path):
    for name in {g[0] for g in docs_tables.GENERATED}:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        text = (ROOT / name).read_text()
        for _, begin, end, _ in (g for g in docs_tables.GENERATED if g[0] == name):
            text = docs_tables.replace_section(text, begin, end, f"{begin}\n| stale |\n{end}")
        (tmp_path / name).write_text(text)
    assert docs_tables.write(tmp_path) == sorted({g[0] for g in docs_tables.GENERATED})
    for name in {g[0] for g in docs_tables.GENERATED}:
        assert (tmp_path / name).read_text() == (ROOT / name).read_text()
    assert docs_tables.write(tmp_path) == []


# --------------------------------------------------------------------------------------------
# The repository stands alone and speaks of the software: no citation of a reference file that is not in
# it, and no text that tells how the repository was made.
# --------------------------------------------------------------------------------------------

ROOT = README.parent
TEXT_SUFFIXES = {".py", ".md", ".toml", ".sh", ".txt", ".cfg", ".ini", ".json", ".yaml", ".yml", ".csv"}
#: Text files without a suffix that are checked too.
TEXT_NAMES = {".ci/run", ".gitignore"}
#: Records of measurements, kept as they were written (the dated log describes them).
NOT_CHECKED = ("benchmarks/data/",)


def _j(*parts: str) -> str:
    """A word spelt in pieces, so that this file does not match the patterns it declares."""
    return "".join(parts)


#: What tells how the repository was made rather than what the software does, each with why. Words in pieces
#: (see _j). Case-insensitive unless the pattern sets its own flags.
BUILD_HISTORY = {
    rf"\b{_j('sess', 'ions?')}\b": "when the work was done, not what it made",
    rf"\b{_j('hel', 'pers?')}\b": "who did the work, not what the code does",
    rf"\b{_j('iss', 'ues?')} ?#?\d+": "an issue number",
    r"(?:^|[\s(\[,;])#\d+\b": "an issue or pull-request number",
    rf"\b{_j('st', 'op')} \d+\b": "a numbered stop",
    rf"\b{_j('se', 'ed')}(?:'s)? (?:eq\b|equation|{_j('rep', 'ort')})": "the seed document (cite the paper, or "
    "docs/algorithm.md's sections, or 'the extension study')",
    rf"\bthe {_j('se', 'ed')}(?:'s)? (?:study|table|figures?|numbers?|rule|tasks|grid|budget|experiments|"
    r"contribution|reports|writes|used|evaluates|tried|plots|saw)\b": "the seed document",
    rf"(?-i:\b{_j('SP', 'EC')}\b)": "an algorithm reference that is not in the repository",
    rf"(?-i:\b{_j('C', 'EO')}\b)": "the project's organisation",
    _j("/wo", "rk/") + "|" + _j(r"\.\./sha", "red/") + "|" + _j(r"\bsha", r"red/(?:S", "PEC|seed|STYLE)"): "a path "
    "of the machine the repository was made on",
}
_BUILD_HISTORY = [(re.compile(p, re.I), why) for p, why in BUILD_HISTORY.items()]


def _checked_files() -> list[str]:
    """The repository's text files that git tracks or would (every file when the tree is not a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):
        out = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]
    return sorted(
        f
        for f in out
        if (Path(f).suffix in TEXT_SUFFIXES or f in TEXT_NAMES)
        and not f.startswith(NOT_CHECKED)
        and "__pycache__" not in f
        and ".egg-info" not in f
        and (ROOT / f).is_file()
    )


def build_history(text: str) -> list[tuple[int, str, str]]:
    """(line, match, why) of every line of ``text`` that tells how the repository was made."""
    return [
        (i, m.group(0), why)
        for i, line in enumerate(text.splitlines(), 1)
        for pattern, why in _BUILD_HISTORY
        if (m := pattern.search(line))
    ]


def test_the_build_history_patterns_catch_what_they_are_for():
    caught = [
        _j("measured in the sixth ses", "sion"),
        _j("a hel", "per-3 run"),
        _j("(iss", "ue 12, item 4)"),
        _j("see ", "#", "35"),
        _j("until st", "op 28"),
        _j("log pi (se", "ed Eq. 7)"),
        _j("the se", "ed report's Table 1"),
        _j("the se", "ed's Figure 3"),
        _j("as the se", "ed reports"),
        _j("", "SP", "EC.md §4"),
        _j("read ../", "shared/SP", "EC.md"),
        _j("runs in /", "work/runs/study"),
    ]
    for text in caught:
        assert build_history(text), text
    allowed = [
        "maxentdp sweep seed-table1 --runs-dir runs/",
        "seed 0's return; each seed's first evaluation; --seeds 0,1",
        "[algorithm §7](algorithm.md#7-temperature-autotuning) and {alg}#4-critics",
        "spec = gym.spec(ENV_ID)",
        "a Ctrl-C stops 2 trials",
        "--runs-dir /shared/runs on an NFS mount",
    ]
    for text in allowed:
        assert not build_history(text), (text, build_history(text))


def test_no_text_tells_how_the_repository_was_made():
    files = _checked_files()
    assert {"README.md", "docs/algorithm.md", "src/maxentdp/diffusion.py", "benchmarks/RESULTS.md"} <= set(files)
    assert ".ci/run" in files and "mkdocs.yml" in files and not any(f.startswith("benchmarks/data/") for f in files)
    found = {}
    for f in files:
        hits = build_history((ROOT / f).read_text(encoding="utf-8", errors="replace"))
        if hits:
            found[f] = hits
    assert not found, (
        "these lines tell how the repository was made; say what the software does, and cite papers (author, year, "
        f"equation) and docs/algorithm.md's sections: {found}"
    )


def test_the_api_page_shows_the_readme_example():
    # docs/api.md repeats the README's example, which tests/test_api.py runs: the copy may not drift from it
    def example(text):
        return re.search(r"<!-- [^>]*test_readme_example[^>]*-->\n```python\n(.*?)```", text, re.S).group(1)

    assert example((ROOT / "docs" / "api.md").read_text()) == example(README.read_text())


def test_the_site_lists_every_page_and_only_pages_that_exist():
    # mkdocs.yml's nav names every page under docs/ once (a page outside it is unreachable), and no missing one
    nav = re.findall(r"^\s*- (?:[^:\n]+|\"[^\"]+\"): (\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), flags=re.M)
    pages = sorted(str(p.relative_to(ROOT / "docs")) for p in (ROOT / "docs").rglob("*.md"))
    assert len(nav) == len(set(nav)) and sorted(nav) == pages, (sorted(set(nav) ^ set(pages)), nav)


def test_algorithm_page_is_linked_and_its_sections_exist():
    text = README.read_text()
    assert "(docs/algorithm.md)" in text
    page = (ROOT / "docs" / "algorithm.md").read_text()
    headings = re.findall(r"^## (\d+)\. ", page, flags=re.M)
    assert headings == [str(i) for i in range(1, len(headings) + 1)] and len(headings) >= 11
    # every "docs/algorithm.md §N" (or "§N, §M", "§N and §M", "§N–M") cited in the checked files exists
    cited = re.compile(r"algorithm(?:\.md)?((?:,? (?:and )?§\d+(?:[–-]\d+)?)+)")
    n_cited = 0
    for f in _checked_files():
        for group in cited.findall((ROOT / f).read_text(encoding="utf-8", errors="replace")):
            for n in re.findall(r"\d+", group):
                n_cited += 1
                assert n in headings, f"{f} cites docs/algorithm.md §{n}, which does not exist"
    assert n_cited > 10


def _is_module(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except ImportError:  # a parent is a module, not a package
        return False


def test_algorithm_page_names_only_functions_that_exist():
    import importlib

    page = (ROOT / "docs" / "algorithm.md").read_text()
    src = ROOT / "src" / "maxentdp"
    modules = {p.stem for p in src.glob("*.py")} | {p.parent.name for p in src.glob("*/__init__.py")}
    alternatives = "|".join(sorted(modules))
    names = set(re.findall(rf"`((?:{alternatives})(?:\.[A-Za-z_]\w*)+)`", page))
    assert len(names) > 30 and any(n.startswith("policies.") for n in names)
    for name in sorted(names):
        parts = name.split(".")
        # the longest prefix that is a module of the package (policies.gaussian), then attributes
        n = max(i for i in range(1, len(parts) + 1) if _is_module(".".join(["maxentdp", *parts[:i]])))
        obj, attrs = importlib.import_module(".".join(["maxentdp", *parts[:n]])), parts[n:]
        for a in attrs:
            assert hasattr(obj, a), f"docs/algorithm.md names `{name}`, which does not exist"
            obj = getattr(obj, a)
