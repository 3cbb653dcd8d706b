"""A self-contained HTML report: sections of text, tables and images embedded as data URIs."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.io.atomic import atomic_output

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.6em 0; } td, th { border: 1px solid #ccc; padding: 3px 8px; }
th { background: #f3f3f3; } .figs { display: flex; flex-wrap: wrap; gap: 10px; }
figure { margin: 0; } figure img { width: 260px; border: 1px solid #bbb; }
figcaption { font-size: 0.82em; max-width: 260px; } .wide img { width: 100%; max-width: 700px; }
.ok { color: #1a7f37; font-weight: 600; } .bad { color: #b42318; font-weight: 600; }
code, pre { background: #f6f8fa; padding: 1px 4px; }
iframe { width: 100%; height: 620px; border: 1px solid #bbb; }
"""


def image_data_uri(image_rgb: NDArray[np.uint8], max_side: int = 480, quality: int = 85) -> str:
    """A JPEG data URI of an RGB image, downscaled so its longer side is at most `max_side`."""
    h, w = image_rgb.shape[:2]
    scale = min(1.0, max_side / max(h, w))
    if scale < 1.0:
        image_rgb = cast(NDArray[np.uint8], cv2.resize(image_rgb, (int(w * scale), int(h * scale)),
                                                       interpolation=cv2.INTER_AREA))
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("cannot encode image")
    return "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode()


def file_data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(Path(path).read_bytes()).decode()


@dataclass
class Report:
    """Build the page section by section, then `write` it."""

    title: str
    parts: list[str] = field(default_factory=list)

    def heading(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def paragraph(self, text: str, raw: bool = False) -> None:
        self.parts.append(f"<p>{text if raw else html.escape(text)}</p>")

    def code(self, text: str) -> None:
        self.parts.append(f"<pre>{html.escape(text)}</pre>")

    def table(self, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                       for row in rows)
        self.parts.append(f"<table><tr>{head}</tr>{body}</table>")

    def figures(self, items: list[tuple[str, str]], wide: bool = False) -> None:
        """Images (data URI, caption) side by side."""
        figs = "".join(f'<figure><img src="{uri}" alt="{html.escape(cap)}"><figcaption>'
                       f"{html.escape(cap)}</figcaption></figure>" for uri, cap in items)
        self.parts.append(f'<div class="figs{" wide" if wide else ""}">{figs}</div>')

    def iframe(self, src: str, caption: str) -> None:
        self.parts.append(f'<iframe src="{html.escape(src)}" title="{html.escape(caption)}"></iframe>'
                          f"<p>{html.escape(caption)}</p>")

    def write(self, path: str | Path) -> Path:
        page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}"
                f"</title><style>{STYLE}</style></head><body><h1>{html.escape(self.title)}</h1>"
                + "\n".join(self.parts) + "</body></html>")
        out = Path(path)
        with atomic_output(out) as tmp:
            tmp.write_text(page, encoding="utf-8")
        return out
