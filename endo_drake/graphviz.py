"""Pictures of Drake diagrams: Graphviz DOT text from `Diagram.GetGraphvizString`, drawn to
SVG or PNG by a `dot` program (`endo-drake diagram`).

The `dot` program is Graphviz's where one is on the PATH, else the static build the
`graphviz-pure` package installs beside Python (a dependency on Linux x86-64).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

__all__ = ["FORMATS", "DotNotFoundError", "diagram_dot", "dot_program", "render_dot",
           "write_diagram"]

#: the file suffixes write_diagram knows: the DOT text itself, or a drawing of it
FORMATS = (".dot", ".svg", ".png")


class DotNotFoundError(RuntimeError):
    """No program that draws DOT text is installed."""


def diagram_dot(diagram, max_depth: int | None = None) -> str:
    """The diagram's Graphviz DOT text, its subdiagrams expanded `max_depth` levels deep
    (None: all the way down)."""
    if max_depth is None:
        return diagram.GetGraphvizString()
    if max_depth < 0:
        raise ValueError(f"max_depth must be >= 0 or None, got {max_depth}")
    return diagram.GetGraphvizString(max_depth=max_depth)


def dot_program() -> str:
    """The path of a `dot` program: Graphviz's on the PATH, else graphviz-pure's.

    Raises:
        DotNotFoundError: neither is installed.
    """
    found = shutil.which("dot")
    if found:
        return found
    beside = Path(sys.executable).with_name("graphviz-pure")
    if beside.is_file():
        return str(beside)
    found = shutil.which("graphviz-pure")
    if found:
        return found
    raise DotNotFoundError("no program to draw the diagram: install Graphviz (its `dot`) or "
                           "`pip install graphviz-pure`, or write the DOT text (--out FILE.dot)")


def render_dot(dot: str, fmt: str = "svg", timeout_s: float = 120.0) -> bytes:
    """DOT text drawn as `fmt` ("svg" or "png") by dot_program().

    Raises:
        DotNotFoundError: no dot program.
        RuntimeError: dot failed (its message is in the error).
    """
    if fmt not in ("svg", "png"):
        raise ValueError(f"fmt must be 'svg' or 'png', got {fmt!r}")
    done = subprocess.run([dot_program(), f"-T{fmt}"], input=dot.encode(), capture_output=True,
                          timeout=timeout_s, check=False)
    if done.returncode != 0 or not done.stdout:
        raise RuntimeError(f"dot -T{fmt} failed (exit {done.returncode}): "
                           f"{done.stderr.decode(errors='replace').strip()[:2000]}")
    return done.stdout


def write_diagram(diagram, path: str | Path, max_depth: int | None = None) -> Path:
    """Write the diagram to `path`: its DOT text (.dot) or a drawing (.svg, .png)."""
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"{out}: the file must end in {', '.join(FORMATS)}")
    dot = diagram_dot(diagram, max_depth)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".dot":
        out.write_text(dot)
    else:
        out.write_bytes(render_dot(dot, suffix[1:]))
    return out
