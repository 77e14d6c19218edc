"""`--help` as clean as a CleanRL script's, for every script of the project (tyro 1.0, pinned).

- `cli(Args)` is `tyro.cli` with each flag's help one paragraph (tyro prints a docstring's continuation lines,
  indented as the code is, as line breaks in mid-sentence), a script's description in its paragraphs and example
  lines (not run together into one), and no `{None}` in a metavar (`INT`, not
  `{None}|INT`; `{text,reference}`, not `{None,text,reference}`): None is the flag left out, which its help says.
- A script's `--help` opens with its docstring, up to the paragraph "Reading order" (`description`).
- `resolved(text)`: for a field whose None default means something ("the grid's own", "plad: 0.9; dense: 0"),
  the help says that, once, in place of "(default: None)".
Standard library and tyro only: `sweep.py` and `report.py` use it without JAX.
"""

import sys

import tyro
from tyro import _strings

_join_union_metavars = _strings.join_union_metavars


def _without_none(metavars) -> str:
    parts = [m for m in metavars if m != "{None}"]
    return _join_union_metavars(parts or list(metavars))


def one_paragraph(text: str) -> str:
    """A help text's lines joined into paragraphs. The lines after the first are first dedented by their common
    indentation (a field's docstring is indented as the code is); a blank line still ends a paragraph, and a line
    indented further (a script's usage examples) keeps its own line."""
    lines = text.strip("\n").split("\n")
    margin = min((len(line) - len(line.lstrip()) for line in lines[1:] if line.strip()), default=0)
    out = []
    for i, line in enumerate(lines):
        line = (line.strip() if i == 0 else line[margin:]).rstrip()
        if not line:
            out.append("\n\n" if out and out[-1] != "\n\n" else "")
        elif line[0].isspace() or not out or out[-1] == "\n\n":
            out.append(("\n" if out and out[-1] != "\n\n" else "") + line)
        else:
            out.append(" " + line)
    return "".join(out).strip()


def description(doc: str) -> str:
    """A script's docstring as the description its --help opens with: its paragraphs up to the one that starts
    "Reading order" (that one and what follows are for a reader of the code, not a user of the flags)."""
    paragraphs = (doc or "").strip().split("\n\n")
    ends = [i for i, p in enumerate(paragraphs) if p.startswith("Reading order")]
    return "\n\n".join(paragraphs[:ends[0]] if ends else paragraphs)


def patch_tyro():
    """The two changes to tyro's help above (idempotent; nothing else of tyro changes)."""
    _strings.remove_single_line_breaks = one_paragraph
    _strings.join_union_metavars = _without_none


def cli(args_type: type, **kwargs):
    """tyro.cli, its help patched; the description, unless given, from the docstring of the module of args_type."""
    patch_tyro()
    kwargs.setdefault("description", description(sys.modules[args_type.__module__].__doc__))
    return tyro.cli(args_type, **kwargs)


def resolved(text: str):
    """What --help prints in place of "(default: None)" for a field whose None default is resolved at run time."""
    return tyro.conf.arg(help_behavior_hint=f"(default: {text})")
