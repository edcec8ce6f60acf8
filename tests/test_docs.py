"""The docs describe today's code: every file they name exists, every name in the paper's
map resolves, and the table of figures is that of the current runs."""
from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]  # docs/history/ is the record, not today


def test_every_file_the_docs_name_exists():
    missing = []
    for doc in DOCS:
        for path in re.findall(r"`((?:vinn|tests|deploy|examples|protos)/[\w./-]+\.(?:py|proto|toml|yaml|json))`",
                               doc.read_text()):
            if not (ROOT / path).exists():
                missing.append(f"{doc.name}: {path}")
    assert not missing, missing


def test_every_link_in_the_docs_leads_somewhere():
    """Relative links and pictures, the records in docs/history/ included."""
    broken = []
    for doc in [*DOCS, *sorted((ROOT / "docs" / "history").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" not in target and not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target}")
    assert not broken, broken


def _resolve(dotted: str) -> bool:
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module("vinn." + ".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_the_paper_map_names_code_that_exists():
    """docs/design.md's table: each equation's code, by its name under vinn."""
    text = (ROOT / "docs" / "design.md").read_text()
    table = text[text.index("## The paper in the code"):text.index("## The run time")]
    names = set(re.findall(r"`((?:nets|runtime|training|data|config|motion)\.[\w.]+)`", table))
    assert len(names) > 15 and not [n for n in names if not _resolve(n)], sorted(n for n in names if not _resolve(n))


def test_the_table_of_figures_is_that_of_the_current_runs():
    r = subprocess.run([sys.executable, "-m", "vinn", "figures", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
