"""Marker regions of a markdown file, kept in step with generated sections.

A region is the text between an opening and a closing marker of one key::

    <!-- report:pendulum_defaults -->
    (generated: replaced on every --write, compared on every --check)
    <!-- /report:pendulum_defaults -->

:func:`render_regions` replaces the inside of every region by the section of its key (from
:func:`bayes_policy_search.report.markdown_sections`), keeping everything outside the markers
as is; :func:`stale_regions` names the regions whose inside differs. Both take the sections as
a plain mapping of key to markdown and know nothing of rows or experiments; an unclosed marker
or a key without a section is a one-line error naming the file.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

__all__ = ["render_regions", "stale_regions"]

_OPEN_RE = re.compile(r"<!-- report:(?P<key>[A-Za-z0-9_-]+) -->")
_REGION_RE = re.compile(
    r"<!-- report:(?P<key>[A-Za-z0-9_-]+) -->(?P<body>.*?)<!-- /report:(?P=key) -->", re.S
)


def _regions(text: str, source: str) -> list[re.Match[str]]:
    regions = list(_REGION_RE.finditer(text))
    opened = [m.group("key") for m in _OPEN_RE.finditer(text)]
    if len(opened) != len(regions):
        closed = {m.group("key") for m in regions}
        key = next((k for k in opened if k not in closed), opened[-1])
        raise ValueError(
            f"{source}: <!-- report:{key} --> has no matching <!-- /report:{key} -->; add it"
        )
    return regions


def _body(content: str) -> str:
    return "\n" + content.rstrip("\n") + "\n"


def _content(sections: Mapping[str, str], key: str, source: str) -> str:
    if key not in sections:
        known = ", ".join(sorted(sections))
        raise ValueError(
            f"{source}: marker report:{key} names no experiment with rows (known: {known})"
        )
    return sections[key]


def render_regions(text: str, sections: Mapping[str, str], source: str = "markdown") -> str:
    """``text`` with the inside of every ``<!-- report:KEY -->`` ... ``<!-- /report:KEY -->``
    region replaced by ``sections[KEY]``; everything outside the markers is kept as is.

    Raises:
        ValueError: an unclosed marker, or a KEY with no section (one line naming ``source``).
    """
    _regions(text, source)
    for m in _REGION_RE.finditer(text):
        _content(sections, m.group("key"), source)
    return _REGION_RE.sub(
        lambda m: (
            f"<!-- report:{m.group('key')} -->"
            f"{_body(sections[m.group('key')])}"
            f"<!-- /report:{m.group('key')} -->"
        ),
        text,
    )


def stale_regions(text: str, sections: Mapping[str, str], source: str = "markdown") -> list[str]:
    """Keys of the marker regions of ``text`` whose content differs from ``sections``, in
    order of appearance ([]: all up to date). Raises like :func:`render_regions`."""
    stale = []
    for m in _regions(text, source):
        key = m.group("key")
        if m.group("body") != _body(_content(sections, key, source)) and key not in stale:
            stale.append(key)
    return stale
