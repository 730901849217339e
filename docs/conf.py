"""Sphinx configuration of the sb3-csrl documentation (``make docs``).

The pages are Markdown (myst-parser); the API reference comes from the docstrings (autodoc).
The bundled environments' cards are their class docstrings, which follow gymnasium's
Markdown format (``## Description``, ``## Action Space``, ...): at build time each is
written to ``docs/_generated/<Class>.md`` and included by its page under
``docs/environments/``, so a card says exactly what the docstring says.
"""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import csrl_envs

import sb3_csrl

HERE = Path(__file__).resolve().parent

project = "sb3-csrl"
author = "the sb3-csrl authors"
copyright = "the sb3-csrl authors, MIT license"
release = version = sb3_csrl.__version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.viewcode"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "_generated", "results"]

highlight_language = "none"  # a block without a language is shown as it is
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]

autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True

html_theme = "furo"
html_title = f"sb3-csrl {release}"

#: The environment classes whose docstring is a gymnasium card, and the page that shows it:
#: from the registry of bundled environments (:data:`csrl_envs.BUNDLED_ENVS`).
ENV_CARDS = {
    entry.env_class.__name__: (entry.env_class, f"environments/{entry.card}")
    for entry in csrl_envs.BUNDLED_ENVS
    if entry.env_class is not None
}

_ROLE = re.compile(r"(?<![\w`]):(func|class|meth|mod|data|attr|exc):`([^`]+)`")


def card_markdown(cls: type) -> str:
    """A gymnasium card docstring as a MyST page fragment: Sphinx roles in MyST syntax, the
    module set for their targets, section headings as they are (``##``)."""
    text = _ROLE.sub(r"{\1}`\2`", inspect.getdoc(cls) or "")
    return f"```{{py:currentmodule}} {cls.__module__}\n```\n\n{text}\n"


def environments_index() -> str:
    """The environments index's generated part: the registry's table and the cards' toctree."""
    pages = "\n".join(entry.card for entry in csrl_envs.BUNDLED_ENVS)
    return f"{csrl_envs.registry.env_table()}\n```{{toctree}}\n:hidden:\n\n{pages}\n```\n"


def write_generated(out: Path = HERE / "_generated") -> None:
    """Write ``docs/_generated/``: each card (``<Class>.md``) and the environments index's table
    (``environments.md``); a file there that the registry no longer makes is removed, so a
    leftover cannot stand in for a missing card."""
    out.mkdir(exist_ok=True)
    files = {f"{name}.md": card_markdown(cls) for name, (cls, _) in ENV_CARDS.items()}
    files["environments.md"] = environments_index()
    for stale in set(p.name for p in out.iterdir()) - set(files):
        (out / stale).unlink()
    for name, text in files.items():
        path = out / name
        if not path.exists() or path.read_text() != text:  # unchanged files keep Sphinx's cache valid
            path.write_text(text)


def point_to_card(app, what, name, obj, options, lines) -> None:
    """In the API reference, an environment's class docstring (its card, in Markdown) is
    replaced by its summary line and a link to the card's page."""
    for cls, page in ENV_CARDS.values():
        if what == "class" and obj is cls:
            summary = next((line for line in lines if line.strip()), "")
            lines[:] = [summary, "", f"The environment's card (from this docstring): :doc:`/{page}`.", ""]


write_generated()


def setup(app):
    app.connect("autodoc-process-docstring", point_to_card)
