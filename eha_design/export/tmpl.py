"""The export's text templates: files under ``templates/`` (the C wrapper, check and bench
programs, the Makefile, the Python module and check, the READMEs), read where they are used.

Templates are ``string.Template`` text (``${name}`` placeholders), filled by the renderers in
:mod:`eha_design.export.c` and :mod:`eha_design.export.python`; keeping them as files lets
them be read (and diffed) as the C and Python they are.
"""

from __future__ import annotations

from importlib import resources


def template(name: str) -> str:
    """The text of ``templates/<name>`` (e.g. ``"c/header.h.tmpl"``)."""
    return resources.files(__package__).joinpath("templates", *name.split("/")).read_text(encoding="utf-8")
