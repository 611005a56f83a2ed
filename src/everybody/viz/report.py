"""A self-contained HTML report of a photo fit: one page, no external resources, no JavaScript.

``write_report(rows, OUT)`` writes ``OUT/report.html`` from the rows of
``everybody.viz.person.write_person_outputs``: a header with what the figures assume (the
scale) and an overview table, then for every person the overlay, front and side views and
the input part mask (images embedded as base64 ``data:`` URIs, downscaled for the page),
the measurements, the fit's quality and loss terms, and the warnings; failed items are
listed with their error. Every text is escaped with ``html.escape``.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from everybody.body.parts import PART_NAMES
from everybody.io_utils import atomic_write_text
from everybody.viz.overlays import PART_COLORS

__all__ = ["write_report", "render_report", "REPORT_NAME"]

REPORT_NAME = "report.html"
MAX_PHOTO_SIDE = 1400  # px: embedded photos (overlay, parts) are downscaled to this, as JPEG
MAX_VIEW_SIDE = 900  # px: embedded mesh views stay PNG

_CSS = """
:root { --ink:#1d2330; --muted:#5d6677; --line:#e3e6ec; --card:#fff; --bg:#f3f4f7; --warn:#fff4d6;
        --warn-ink:#7a5200; --bad:#fde4e4; --bad-ink:#8a1c1c; --accent:#2c6fbb; }
* { box-sizing: border-box; }
body { margin: 0; background: var(--bg); color: var(--ink);
       font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; }
main { max-width: 1180px; margin: 0 auto; padding: 24px 20px 40px; }
h1 { font-size: 26px; margin: 0 0 6px; }
h2 { font-size: 20px; margin: 0; word-break: break-all; }
.card { background: var(--card); border-radius: 12px; box-shadow: 0 1px 3px rgba(20,30,50,.12);
        padding: 18px 20px; margin: 0 0 20px; }
.scale { display: inline-block; background: #e8f0fb; color: #123a66; border-radius: 8px; padding: 6px 12px;
         font-weight: 600; margin: 8px 0; }
.muted { color: var(--muted); }
.small { font-size: 13px; }
table { border-collapse: collapse; }
th, td { padding: 5px 10px; text-align: right; border-bottom: 1px solid var(--line); white-space: nowrap; }
th:first-child, td:first-child { text-align: left; }
thead th { font-size: 13px; color: var(--muted); font-weight: 600; }
.overview { width: 100%; margin-top: 10px; }
.overview a { color: var(--accent); text-decoration: none; }
.person-head { display: flex; align-items: baseline; gap: 14px; flex-wrap: wrap; margin-bottom: 4px; }
.badge { font-size: 12px; font-weight: 700; border-radius: 10px; padding: 2px 9px; }
.badge.ok { background: #dff3e4; color: #1e6b34; }
.badge.warn { background: var(--warn); color: var(--warn-ink); }
.pics { display: flex; flex-wrap: wrap; gap: 12px; margin: 12px 0; align-items: flex-start; }
figure { margin: 0; display: table; }
figure img { display: block; max-height: 320px; max-width: 100%; height: auto; border-radius: 8px;
             border: 1px solid var(--line); background: #f5f5f5; }
figcaption { display: table-caption; caption-side: bottom; font-size: 12px; color: var(--muted); padding-top: 4px; }
.facts { display: flex; flex-wrap: wrap; gap: 28px; align-items: flex-start; }
.facts h3 { font-size: 14px; margin: 0 0 4px; color: var(--muted); text-transform: uppercase; letter-spacing: .04em; }
ul.warnings { list-style: none; padding: 0; margin: 10px 0 0; }
ul.warnings li { background: var(--warn); color: var(--warn-ink); border-radius: 8px; padding: 7px 12px;
                 margin: 6px 0; }
ul.failed li { background: var(--bad); color: var(--bad-ink); border-radius: 8px; padding: 7px 12px;
               margin: 6px 0; list-style: none; }
ul.failed { padding: 0; }
.legend span.sw { display: inline-block; width: 12px; height: 12px; border-radius: 3px; margin: 0 4px 0 12px;
                  vertical-align: -1px; }
code { font-family: ui-monospace, "DejaVu Sans Mono", monospace; font-size: 13px; }
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: Any, scale: float = 1.0, unit: str = "", nd: int = 1) -> str:
    if v is None:
        return "&ndash;"
    try:
        f = float(v) * scale
    except (TypeError, ValueError):
        return _e(v)
    if not math.isfinite(f):
        return "&ndash;"
    return _e(f"{f:.{nd}f}{unit}")


def _data_uri(path: Path, photo: bool) -> str | None:
    """Base64 data URI of an image file, downscaled; JPEG for photos, PNG for mesh views (a view
    PNG that needs no downscaling is embedded as written: re-encoding it cost 40 ms a view)."""
    if not path.is_file():
        return None
    with Image.open(path) as im:
        side = MAX_PHOTO_SIDE if photo else MAX_VIEW_SIDE
        if not photo and im.format == "PNG" and max(im.size) <= side:
            return f"data:image/png;base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"
        im = im.convert("RGB")
        if max(im.size) > side:
            k = side / max(im.size)
            im = im.resize((max(1, round(im.width * k)), max(1, round(im.height * k))), Image.LANCZOS)
        buf = io.BytesIO()
        if photo:
            im.save(buf, format="JPEG", quality=88, optimize=True)
            mime = "image/jpeg"
        else:
            im.save(buf, format="PNG", optimize=True)
            mime = "image/png"
    return f"data:{mime};base64,{base64.b64encode(buf.getvalue()).decode('ascii')}"


_PICTURES = (
    ("overlay", True, "Fitted mesh over the photo"),
    ("front", False, "Front view of the fitted mesh"),
    ("side", False, "Side view"),
    ("parts", True, "Input part mask and keypoints; white line: the fitted mesh's outline"),
)
_MEASURES = (
    ("Height", "height_m", 100.0, " cm", 1),
    ("Chest", "chest_m", 100.0, " cm", 1),
    ("Waist", "waist_m", 100.0, " cm", 1),
    ("Hip", "hip_m", 100.0, " cm", 1),
    ("Mass", "mass_kg", 1.0, " kg", 1),
    ("BMI", "bmi", 1.0, " kg/m\u00b2", 1),
)


def _person(row: Mapping[str, Any], k: int, root: Path) -> str:
    stem = str(row.get("stem"))
    warnings = [str(w) for w in row.get("warnings") or []]
    badge = (f'<span class="badge warn">{len(warnings)} warning{"s" * (len(warnings) != 1)}</span>'
             if warnings else '<span class="badge ok">no warnings</span>')  # fmt: skip
    out = [f'<section class="card person" id="p{k}">', '<div class="person-head">', f"<h2>{_e(stem)}</h2>", badge]
    if row.get("source"):
        out.append(f'<span class="muted small">from {_e(row["source"])}</span>')
    out.append("</div>")
    if warnings:
        out.append('<ul class="warnings">' + "".join(f"<li>&#9888; {_e(w)}</li>" for w in warnings) + "</ul>")
    pics = row.get("pictures") or {}
    figs = []
    for key, photo, caption in _PICTURES:
        if key == "parts" and row.get("mask_kind") == "silhouette":
            caption = caption.replace("part mask", "silhouette")
        elif key == "parts" and row.get("mask_kind") is None:
            caption = "Input keypoints; white line: the fitted mesh's outline"
        if key not in pics:
            continue
        uri = _data_uri(root / str(pics[key]), photo)
        if uri is None:
            continue
        figs.append(f'<figure class="{key}"><img src="{uri}" alt="{_e(caption)}">'
                    f"<figcaption>{_e(caption)}</figcaption></figure>")  # fmt: skip
    if figs:
        out.append('<div class="pics">' + "".join(figs) + "</div>")
    else:
        out.append('<p class="muted">No pictures.</p>')
    # measurements
    meas = ["<div><h3>Measurements</h3><table class=\"meas\"><tbody>"]
    for label, key, scale, unit, nd in _MEASURES:
        meas.append(f"<tr><td>{_e(label)}</td><td>{_num(row.get(key), scale, unit, nd)}</td></tr>")
    meas.append(f'</tbody></table><p class="muted small">scale: {_e(row.get("scale") or "-")}</p></div>')
    # fit quality
    q = ["<div><h3>Fit</h3><table class=\"fit\"><tbody>"]
    frac = row.get("keypoint_error_frac")
    kp = _num(row.get("keypoint_error_px"), 1, " px", 1)
    if frac is not None:
        kp += _e(f" ({100 * float(frac):.1f} % of size)")
    ratio = row.get("mask_area_ratio")
    conv = row.get("converged")
    converged = "&ndash;" if conv is None else ("yes" if conv else "no")
    if row.get("recovered_from"):
        converged += _e(f" (refitted from the {row['recovered_from']} start)")
    for label, val in (
        ("Converged", converged),
        ("Silhouette IoU", _num(row.get("silhouette_iou"), 1, "", 2)),
        ("Outline area / fitted", _num(ratio, 1, "", 2)),
        ("Median keypoint error", kp),
        ("Mean keypoint score", _num(row.get("keypoint_score"), 1, "", 2)),
        ("Fit time", _num(row.get("seconds"), 1, " s", 1)),
    ):
        q.append(f"<tr><td>{_e(label)}</td><td>{val}</td></tr>")
    q.append("</tbody></table></div>")
    # losses
    losses = row.get("losses") or {}
    lo = ["<div><h3>Loss terms</h3>"]
    if losses:
        lo.append('<table class="losses"><tbody>')
        for name, v in losses.items():
            lo.append(f"<tr><td>{_e(name)}</td><td>{_num(v, 1, '', 4) if v is None else _e(f'{float(v):.4g}')}</td></tr>")
        lo.append("</tbody></table>")
    else:
        lo.append('<p class="muted small">none recorded</p>')
    lo.append("</div>")
    out.append('<div class="facts">' + "".join(meas) + "".join(q) + "".join(lo) + "</div>")
    if row.get("mesh"):
        out.append(f'<p class="muted small">Mesh: <code>{_e(row["mesh"])}</code> (metres, Y up, +Z towards the camera of the photo)</p>')
    out.append("</section>")
    return "\n".join(out)


def render_report(rows: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str],
                  title: str = "Body measurements") -> str:  # fmt: skip
    """The report's HTML text (see ``write_report``); picture paths are relative to ``out_dir``."""
    root = Path(out_dir)
    ok = [r for r in rows if r.get("status") == "ok"]
    failed = [r for r in rows if r.get("status") != "ok"]
    scales = sorted({str(r.get("scale")) for r in ok if r.get("scale")})
    head = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body><main>",
        '<section class="card">',
        f"<h1>{_e(title)}</h1>",
        f'<p class="muted">{len(ok)} fitted person{"s" * (len(ok) != 1)}'
        + (f", {len(failed)} failed" if failed else "") + "</p>",
    ]
    if scales:
        head.append('<div class="scale">Figures assume: ' + _e("; ".join(scales)) + "</div>")
    head.append(
        '<p class="small muted">A photo does not fix absolute size: without a known height the figures '
        "take the body model's own size prior; with one, all lengths scale with it, mass with its cube. "
        "Girths are measured on the fitted body standing straight, the way a tape goes round (bridging "
        "hollows): chest at the fullest part below the armpits, hip at the widest part above the crotch, "
        "waist as the body model defines it. Clothing is not modelled.</p>"
    )
    if ok:
        head.append('<table class="overview"><thead><tr><th>person</th>'
                    + "".join(f"<th>{_e(m[0])}</th>" for m in _MEASURES) + "<th>warnings</th></tr></thead><tbody>")  # fmt: skip
        for k, r in enumerate(rows):
            if r.get("status") != "ok":
                continue
            cells = "".join(f"<td>{_num(r.get(m[1]), m[2], m[3], m[4])}</td>" for m in _MEASURES)
            head.append(f'<tr><td><a href="#p{k}">{_e(r.get("stem"))}</a></td>{cells}'
                        f"<td>{len(r.get('warnings') or [])}</td></tr>")  # fmt: skip
        head.append("</tbody></table>")
    legend = "".join(
        f'<span class="sw" style="background:rgb({c[0]},{c[1]},{c[2]})"></span>{_e(n.replace("_", " "))}'
        for n, c in zip(PART_NAMES, np.asarray(PART_COLORS)[1:].tolist(), strict=True)
    )
    head.append(f'<p class="legend small muted">Part colours:{legend}</p></section>')
    body = [_person(r, k, root) for k, r in enumerate(rows) if r.get("status") == "ok"]
    tail = []
    if failed:
        tail.append('<section class="card"><h2>Failed</h2><ul class="failed">')
        tail += [f"<li><code>{_e(r.get('stem'))}</code>: {_e(r.get('error') or 'unknown error')}</li>" for r in failed]
        tail.append("</ul></section>")
    tail.append('<p class="small muted">Made by everybody. Meshes: metres, right-handed, Y up, feet on '
                "y = 0, +Z towards the photo's camera (a person facing the camera faces +Z).</p></main></body></html>")  # fmt: skip
    return "\n".join(head + body + tail) + "\n"


def write_report(rows: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str],
                 title: str = "Body measurements") -> Path:  # fmt: skip
    """Write ``out_dir/report.html`` (one self-contained page, written atomically); returns its path.

    ``rows``: ``write_person_outputs``'s rows (failed items included); their picture paths are
    relative to ``out_dir``.
    """
    return atomic_write_text(Path(out_dir) / REPORT_NAME, render_report(rows, out_dir, title))
