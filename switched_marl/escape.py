"""Escaping of user-given text (card ids and descriptions, algorithm and suite names) for
every output format, so that such text renders as itself: markdown, LaTeX, HTML and rich
terminal markup never interpret it.

Each writer escapes the values it interpolates, never its own markup; one function per
format lives here so that every table writer escapes alike.
"""

from __future__ import annotations

import html
import re
from typing import Any

__all__ = ["html_text", "md_text", "mpl_text", "rich_text", "tex_text"]

# CommonMark treats any ASCII punctuation after a backslash as a literal; these are the
# characters that start emphasis, code, links, raw HTML, tables, headings, entities, math
# (GitHub's $...$) or strike-through.
_MD_SPECIAL = re.compile(r"([\\`*_\[\]<>|~&#$!{}])")
_MD_LINE_START = re.compile(r"^(\s*)([-+=]|\d+[.)])", re.MULTILINE)

_TEX = {
    "\\": r"\textbackslash{}",
    "{": r"\{",
    "}": r"\}",
    "$": r"\$",
    "&": r"\&",
    "#": r"\#",
    "^": r"\textasciicircum{}",
    "_": r"\_",
    "%": r"\%",
    "~": r"\textasciitilde{}",
    "<": r"\textless{}",
    ">": r"\textgreater{}",
    "|": r"\textbar{}",
    "±": r"$\pm$",
    "†": r"\dag{}",
}
_TEX_SPECIAL = re.compile("|".join(re.escape(c) for c in _TEX))


def md_text(text: Any) -> str:
    """``text`` as literal markdown: punctuation that markdown interprets is
    backslash-escaped, a leading list or heading marker too, newlines become spaces."""
    s = " ".join(str(text).splitlines())
    s = _MD_SPECIAL.sub(r"\\\1", s)
    return _MD_LINE_START.sub(r"\1\\\2", s)


def tex_text(text: Any) -> str:
    """``text`` as literal LaTeX (text mode): every special character escaped."""
    return _TEX_SPECIAL.sub(lambda m: _TEX[m.group(0)], " ".join(str(text).splitlines()))


def html_text(text: Any) -> str:
    """``text`` as literal HTML (quotes included, so it is safe in attributes too)."""
    return html.escape(str(text), quote=True)


def mpl_text(text: Any) -> str:
    """``text`` for a matplotlib label or title: ``$`` escaped, so it never starts
    mathtext."""
    return str(text).replace("$", r"\$")


def rich_text(text: Any, style: str | None = None) -> Any:
    """``text`` as a :class:`rich.text.Text`: rich prints it as is, never as markup (and
    strips terminal control codes)."""
    from rich.text import Text

    return Text(str(text), style=style or "")
