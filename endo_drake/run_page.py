"""index.html of a `endo-drake simulate` folder: one page with the run's summary, the
endoscope view as a video with the loop's overlay (endo_drake.loop_view), the plots and a
link to the Meshcat replay. Every link is relative: the folder can be moved or served as is.
"""

from __future__ import annotations

import html
from pathlib import Path

__all__ = ["PLOTS", "write_run_page"]

#: the plots of simulate.write_plots and what each shows
PLOTS = {
    "image_trajectory.png": "The tracked tip in the image (normalized radius), zones A, B, C",
    "zone_presence.png": "Time in each zone, against the paper's users",
    "correction_times.png": "How long each correction took",
    "depth_over_time.png": "Depth of the tracked tip: truth and the EKF's estimate",
    "tip_path_3d.png": "The endoscope tip's path in the incision frame",
}

_STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.1em; margin-top: 1.5em; }
pre { background: #f4f4f4; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; max-width: 520px; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
video { max-width: 100%; border: 1px solid #ddd; background: #000; }
.legend span { margin-right: 1.2em; font-size: 0.85em; }
"""

_LEGEND = ("tool mask (purple tint)", "measured tips (discs: left yellow, right green)",
           "EKF estimates (rings)", "tracked point: estimate (white ring), truth (white cross)",
           "zone A (green ring), B (orange ring), C outside")


def write_run_page(out: str | Path, report: dict, summary: str) -> Path:
    """Write out/index.html for the files of a simulate folder that exist (view.webm or
    view.avi, the plots, replay.html, report.json, measurements.csv, summary.txt)."""
    folder = Path(out)
    loop = report.get("loop", {})
    title = (f"endo-drake simulate: {loop.get('oracle', '?')}, servo {loop.get('method', '?')}, "
             f"plant {loop.get('plant', '?')}, seed {report.get('seed', '?')}")
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
             f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    links = [f'<a href="{name}">{name}</a>' for name in
             ("replay.html", "report.json", "summary.txt", "measurements.csv")
             if (folder / name).is_file()]
    if links:
        parts.append("<p>" + " · ".join(links) + "</p>")
    if (folder / "replay.html").is_file():
        parts.append('<p>The <a href="replay.html">Meshcat replay</a> plays the run in 3D (the '
                     "trainer's walls see-through; spheres: the EKF's estimates, yellow lines: "
                     "the camera's view to z*).</p>")
    video = next((folder / n for n in ("view.webm", "view.avi") if (folder / n).is_file()),
                 None)
    if video is not None:
        parts.append("<h2>The endoscope's view</h2>")
        # (the data- attributes say the browser decoded it: tests read them)
        parts.append(f'<video src="{video.name}" width="720" controls loop muted autoplay '
                     f'playsinline onloadedmetadata="this.dataset.duration = this.duration">'
                     f'<a href="{video.name}">{video.name}</a></video>')
        parts.append('<p class="legend">' + "".join(f"<span>{html.escape(t)}</span>"
                                                     for t in _LEGEND) + "</p>")
    parts.append("<h2>Summary</h2>")
    parts.append(f"<pre>{html.escape(summary)}</pre>")
    figures = [(name, caption) for name, caption in PLOTS.items() if (folder / name).is_file()]
    if figures:
        parts.append("<h2>Plots</h2>")
        for name, caption in figures:
            parts.append(f'<figure><a href="{name}"><img src="{name}" '
                         f'alt="{html.escape(caption)}" onload="this.dataset.loaded = 1"></a>'
                         f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("</body></html>\n")
    page = folder / "index.html"
    page.write_text("\n".join(parts))
    return page
