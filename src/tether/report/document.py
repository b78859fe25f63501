"""A report as a list of blocks, written twice: one self-contained HTML file (figures embedded as
base64 PNG, no network) and a markdown twin whose figures are PNG files beside it."""

from __future__ import annotations

import base64
import html
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

from tether.atomic import atomic_write

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1100px; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #333; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: .3em .6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
figure { margin: 1.2em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: .9em; }
.verdict { padding: .5em .8em; border-left: 5px solid #999; background: #f7f7f7; margin: .6em 0; }
.verdict.yes { border-color: #27ae60; background: #eef8f1; }
.verdict.no { border-color: #c0392b; background: #fbeeee; }
.verdict.unclear { border-color: #e67e22; background: #fdf4ea; }
.alarm { color: #c0392b; font-weight: bold; }
.note { color: #555; }
"""


@dataclass
class Document:
    title: str
    blocks: list[tuple] = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("heading", level, text))

    def para(self, text: str, css: str | None = None) -> None:
        self.blocks.append(("para", text, css))

    def bullets(self, items: list[str]) -> None:
        self.blocks.append(("bullets", list(items)))

    def table(self, header: list[str], rows: list[list]) -> None:
        self.blocks.append(("table", list(header), [[str(c) for c in r] for r in rows]))

    def verdict(self, text: str, kind: str) -> None:
        """kind: "yes", "no" or "unclear": how the report colours it."""
        self.blocks.append(("verdict", text, kind))

    def figure(self, name: str, fig, caption: str) -> None:
        """A matplotlib figure, rendered to PNG now and closed."""
        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        self.blocks.append(("figure", name, buf.getvalue(), caption))

    def figures(self) -> dict[str, bytes]:
        return {b[1]: b[2] for b in self.blocks if b[0] == "figure"}

    # ------------------------------------------------------------------ output

    def markdown(self, figure_dir: str) -> str:
        """figure_dir: the figures' folder relative to the markdown file ("" for beside it)."""
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            kind = b[0]
            if kind == "heading":
                out += ["#" * b[1] + " " + b[2], ""]
            elif kind == "para":
                out += [b[1], ""]
            elif kind == "verdict":
                out += [f"> **{b[1]}**", ""]
            elif kind == "bullets":
                out += [f"- {item}" for item in b[1]] + [""]
            elif kind == "table":
                out += ["| " + " | ".join(b[1]) + " |", "|" + "---|" * len(b[1])]
                out += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in b[2]]
                out.append("")
            elif kind == "figure":
                src = f"{figure_dir}/{b[1]}" if figure_dir else b[1]
                out += [f"![{b[3]}]({src})", ""]
        return "\n".join(out)

    def html(self) -> str:
        e = html.escape
        parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
                 f"<title>{e(self.title)}</title>", f"<style>{CSS}</style></head><body>",
                 f"<h1>{e(self.title)}</h1>"]
        for b in self.blocks:
            kind = b[0]
            if kind == "heading":
                parts.append(f"<h{b[1]}>{e(b[2])}</h{b[1]}>")
            elif kind == "para":
                cls = f' class="{b[2]}"' if b[2] else ""
                parts.append(f"<p{cls}>{e(b[1])}</p>")
            elif kind == "verdict":
                parts.append(f'<p class="verdict {b[2]}">{e(b[1])}</p>')
            elif kind == "bullets":
                parts.append("<ul>" + "".join(f"<li>{e(i)}</li>" for i in b[1]) + "</ul>")
            elif kind == "table":
                head = "".join(f"<th>{e(h)}</th>" for h in b[1])
                body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>" for row in b[2])
                parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
            elif kind == "figure":
                data = base64.b64encode(b[2]).decode("ascii")
                parts.append(f'<figure><img alt="{e(b[3])}" src="data:image/png;base64,{data}">'
                             f"<figcaption>{e(b[3])}</figcaption></figure>")
        parts.append("</body></html>")
        return "\n".join(parts)

    def write(self, html_path: str | Path, md_path: str | Path | None = None,
              figure_dir: str | Path | None = None) -> list[Path]:
        """Write the HTML file, and the markdown twin with its figures in `figure_dir` (default:
        a folder named after the markdown file). Every file is written atomically."""
        html_path = Path(html_path)
        md_path = Path(md_path) if md_path is not None else html_path.with_suffix(".md")
        fig_dir = Path(figure_dir) if figure_dir is not None else md_path.with_name(md_path.stem + "_files")
        written = []
        if self.figures():
            fig_dir.mkdir(parents=True, exist_ok=True)
        for name, png in self.figures().items():
            atomic_write(fig_dir / name, png)
            written.append(fig_dir / name)
        rel = os.path.relpath(fig_dir, md_path.parent)
        atomic_write(md_path, self.markdown("" if rel == "." else Path(rel).as_posix()).encode())
        atomic_write(html_path, self.html().encode())
        return [*written, md_path, html_path]
