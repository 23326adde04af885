"""Sphinx configuration of calidea_mi's documentation (``make docs``; offline, no network).

The API reference comes from the docstrings (autodoc + autosummary, NumPy style through
napoleon); the plugin pages from the plugin modules' docstrings; the notebooks are copied from
``../notebooks`` and executed by myst-nb at build time (they are committed without outputs).
"""
from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))  # document the source tree (it mounts plugins/ as calidea_mi.plugins)

project = "calidea_mi"
author = "calidea_mi developers"
copyright = "calidea_mi developers, BSD-3-Clause"
release = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "myst_nb",
]
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
exclude_patterns = ["_build", "**.ipynb_checkpoints"]
autosummary_generate = True
# each object documented once, where it is defined (packages re-export through __all__)
autodoc_default_options = {"members": True, "show-inheritance": True, "ignore-module-all": True}
autodoc_member_order = "bysource"
napoleon_numpy_docstring = True
napoleon_google_docstring = False

# notebooks: executed at build time (the repository keeps them clean)
nb_execution_mode = "cache"  # re-run a notebook only when it changed (docs/_build/.jupyter_cache)
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_kernel_rgx_aliases = {".*": "python3"}
myst_enable_extensions = ["dollarmath"]

html_theme = "alabaster"
html_title = "calidea_mi"
suppress_warnings = ["mystnb.unknown_mime_type"]


def _copy_notebooks() -> None:
    """Copy ../notebooks/*.ipynb next to the docs (Sphinx reads only its source folder)."""
    dest = HERE / "notebooks"
    dest.mkdir(exist_ok=True)
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        shutil.copy2(nb, dest / nb.name)


_copy_notebooks()


_LITERAL = re.compile(r"(``.*?``)")


def _escape_bars(app, what, name, obj, options, lines) -> None:
    """Docstrings write |x| for an absolute value, which reST reads as a substitution (25
    "Undefined substitution" errors, red text on 14 pages): escape it outside literals."""
    for i, line in enumerate(lines):
        if line.lstrip().startswith((">>>", "... ")) or "math:" in line:   # doctests, math: as written
            continue
        lines[i] = "".join(p if p.startswith("``") else p.replace("|", r"\|") for p in _LITERAL.split(line))


def setup(app):
    app.connect("autodoc-process-docstring", _escape_bars)
