"""MkDocs hook (mkdocs.yml ``hooks:``): the figures kept with the benchmark records in ``benchmarks/data/`` are
served as ``figures/<name>.png``, so a page links ``figures/mujoco-100k-fig1.png`` (``../figures/...`` from
``results/``) without a second copy of the file in ``docs/``."""

from pathlib import Path

from mkdocs.structure.files import File

FIGURES = Path(__file__).resolve().parent.parent / "benchmarks" / "data"


def on_files(files, config):
    for png in sorted(FIGURES.glob("*.png")):
        files.append(File.generated(config, f"figures/{png.name}", abs_src_path=str(png)))
    return files
