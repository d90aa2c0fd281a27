"""The README's generated tables match the code; the docs stand alone (every citation resolves inside
the repository)."""

import re
import subprocess
from pathlib import Path

import pytest

from maxentdp import config, docs_tables

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_options_table_is_current():
    text = README.read_text()
    assert docs_tables.BEGIN in text and docs_tables.END in text
    current = text[text.index(docs_tables.BEGIN) : text.index(docs_tables.END) + len(docs_tables.END)]
    assert current == docs_tables.section(), "README's options table is stale: run `python -m maxentdp.docs_tables`"


def test_table_lists_every_option_and_preset_value():
    table = docs_tables.options_table()
    assert "| `--qne-candidates` | 500 | 32 | 32 | integer ≥ 1 |  |" in table  # paper, lite, fast, accepts, resume
    assert "| `--logprob-samples` | 50 | 2 | 4 |" in table
    assert "| `--logprob-rule` | paper | midpoint |  | paper, midpoint |  |" in table
    assert "| `--eval-episodes` | 10 |  | 5 | integer ≥ 0 | yes |" in table
    assert "| `--start-steps` | 10000 | 5000 | 1000 | integer ≥ 0; < --steps; 0 or ≥ --batch-size |  |" in table
    rows = [line for line in table.splitlines() if line.startswith("| `--")]
    assert [r.split("`")[1] for r in rows] == [o.flag for g in config.GROUPS for o in config.options() if o.group == g]
    assert len(rows) == len(docs_tables.Config.__dataclass_fields__)
    # one table per --help group, in that order; every row as many cells as its header
    assert re.findall(r"^### (.+)$", table, flags=re.M) == [g[0].upper() + g[1:] for g in config.GROUPS]
    for line in table.splitlines():
        if line.startswith("|"):
            assert len(re.split(r"(?<!\\)\|", line)) == 9, line
    resume = {r.split("`")[1] for r in rows if r.split(" | ")[-2] == "yes"}
    assert resume == {"--" + n.replace("_", "-") for n in config.RESUME_SAFE} and "--steps" in resume


def test_metrics_tables_are_current():
    # README.md and docs/metrics.md hold the table generated from the update's metric names and the trainer's
    # columns; a stale copy (a metric added, removed or renamed in the code) fails here
    for name, begin, end, make in docs_tables.GENERATED:
        text = (ROOT / name).read_text()
        assert text.count(begin) == 1 and text.count(end) == 1, f"{name} lacks its generated section {begin}"
        current = text[text.index(begin) : text.index(end) + len(end)]
        assert current == make(), f"{name}'s generated table is stale: run `python -m maxentdp.docs_tables --write`"


def test_metrics_table_lists_the_columns_a_run_writes():
    from maxentdp.config import make_config
    from maxentdp.learner import Learner
    from maxentdp.trainer import metric_columns

    rows = dict(docs_tables.metric_rows())
    cfg = make_config("fast", auto_alpha=True, rnd=True, ucb_coef=0.1)
    header = metric_columns(Learner(cfg, 3, 2))
    assert list(rows)[: len(header)] == header  # every column, in metrics.csv's order
    assert rows["train/critic_loss"] == rows["train/episodes"] == rows["eval/return_mean"] == "always"
    assert rows["temperature/alpha_loss"] == "with `--auto-alpha`" and rows["explore/rnd_loss"] == "with `--rnd`"
    assert rows["explore/q_std"] == "with `--ucb-coef` > 0" and rows["perf/update_share"] == "TensorBoard only"
    # a metric without a meaning (or a meaning without a metric) is refused, not rendered as a blank cell
    try:
        docs_tables.METRIC_MEANINGS["train/made_up"] = "nothing"
        with pytest.raises(ValueError, match="train/made_up"):
            docs_tables.metrics_table()
    finally:
        del docs_tables.METRIC_MEANINGS["train/made_up"]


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
# The repository stands alone: no citation of a reference file that is not in it.
# --------------------------------------------------------------------------------------------

ROOT = README.parent
#: Where citations are checked: every tracked text file under these (the README is one file).
CHECKED = ("src", "tests", "docs", "benchmarks", "README.md")
TEXT_SUFFIXES = {".py", ".md", ".toml", ".sh", ".txt", ".cfg", ".ini", ".json", ".yaml", ".yml", ".csv"}
#: An outside algorithm reference, cited by section or by file name (spelt in two pieces so that this
#: file does not match a plain grep for the name itself).
OUTSIDE_REFERENCE = re.compile("SP" + "EC" + r"(\.md| §)")
#: Files still allowed to cite it, relative to the repository root: none since the algorithm core's
#: rewrite (learner.py, policies/); test_outside_reference_allowlist_is_current keeps it current.
ALLOWED_OUTSIDE_REFERENCE: set[str] = set()


def _checked_files() -> list[str]:
    """Files under CHECKED that git tracks or would (every file there when the tree is not a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "--", *CHECKED],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        out = [
            str(p.relative_to(ROOT))
            for c in CHECKED
            for p in ([ROOT / c] if (ROOT / c).is_file() else (ROOT / c).rglob("*"))
            if p.is_file()
        ]
    return sorted(
        f
        for f in out
        if Path(f).suffix in TEXT_SUFFIXES and "__pycache__" not in f and ".egg-info" not in f and (ROOT / f).is_file()
    )


def _citing_files() -> dict[str, list[int]]:
    found = {}
    for f in _checked_files():
        lines = (ROOT / f).read_text(encoding="utf-8", errors="replace").splitlines()
        hits = [i for i, line in enumerate(lines, 1) if OUTSIDE_REFERENCE.search(line)]
        if hits:
            found[f] = hits
    return found


def test_no_citation_of_a_file_outside_the_repository():
    files = _checked_files()
    assert "README.md" in files and "docs/algorithm.md" in files and "src/maxentdp/diffusion.py" in files
    bad = {f: hits for f, hits in _citing_files().items() if f not in ALLOWED_OUTSIDE_REFERENCE}
    assert not bad, (
        "these lines cite an algorithm reference that is not in the repository; cite the paper "
        f"and/or docs/algorithm.md §N instead: {bad}"
    )


def test_outside_reference_allowlist_is_current():
    stale = sorted(ALLOWED_OUTSIDE_REFERENCE - set(_citing_files()))
    assert not stale, f"{stale} no longer cite the outside reference: remove them from ALLOWED_OUTSIDE_REFERENCE"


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
