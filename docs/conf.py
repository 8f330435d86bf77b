"""Sphinx configuration of the sb3-mapprop documentation (the toolchain of Stable-Baselines3's docs).

Build it from the repository root, warnings as errors, as CI does:

    pip install -e ".[docs]"
    python -m sphinx -W --keep-going -b html docs docs/_build/html
"""

import os
import sys

# the package is imported from the checkout, so the pages document the code beside them
sys.path.insert(0, os.path.abspath(".."))

import sb3_mapprop

project = "sb3-mapprop"
author = "sb3-mapprop contributors"
copyright = "sb3-mapprop contributors, MIT license"
version = sb3_mapprop.__version__
release = sb3_mapprop.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
# tables/ holds generated tables that the pages include; they are not pages of their own
exclude_patterns = ["_build", "tables", "Thumbs.db", ".DS_Store"]

myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

# as Stable-Baselines3: members in source order, the signature's type hints in the description
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"show-inheritance": True}
autoclass_content = "class"

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-mapprop {release}"
html_static_path: list[str] = []
