"""One look for every HTML page the toolkit writes: figures, page frame, tables, numbers.

The identification report (:mod:`sysid.report`), the sweep page (:mod:`sysid.sweep`), the
validation report (:mod:`controllers.report`) and the pipeline's index take from here:

* :func:`new_figure` and :func:`figure_html`: matplotlib figures in one style, embedded as PNG
  at twice their display size (:data:`DPI`; a full-width figure is about 1900 px wide and shows
  at 950 CSS px, fonts 13-15 px on the page);
* :func:`page`: the HTML frame (one stylesheet, a navigation line, the verdict box first);
* :func:`html_table`: tables with human headers and units, rows marked ``weak`` or ``bad``;
* :func:`eng`: numbers in engineering notation for pages and terminal tables.

It is in the lowest layer so that every report can import it; matplotlib is imported on first
use only (``dsd params check`` does not pay for it).

Examples
--------
>>> eng(1.5992997e-05), eng(0.046001), eng(2.300126), eng(-185129.0), eng(0.0)
('15.99e-6', '0.046', '2.3', '-185.1e3', '0')
>>> eng(float("nan")), eng(None), eng(0.9999999, 3), eng(12.0, unit="V"), eng(1.0066e-7, 2)
('-', '-', '1', '12 V', '101e-9')
>>> unit_html("kg m^2")
'kg m&sup2;'
>>> t = html_table([{"a": 1.0, "b": "x"}], [("a", "value", "V"), ("b", "name", "")])
>>> print(t.replace("<tbody>", "\\n"))
<table class="tbl"><thead><tr><th>value (V)</th><th>name</th></tr></thead>
<tr><td>1</td><td class="t">x</td></tr></tbody></table>
"""

from __future__ import annotations

import base64
import html
import io
import math
import struct
from pathlib import Path

from . import render

__all__ = [
    "DPI",
    "FULL",
    "HALF",
    "COLORS",
    "new_figure",
    "figure_html",
    "rendering",
    "png_size",
    "page",
    "html_table",
    "Html",
    "Marked",
    "eng",
    "unit_html",
    "verdict_html",
    "INDEX_SLOT",
    "link_index",
    "CSS",
]

#: Pixels per inch of the embedded PNGs: twice the 100 CSS px per inch they are shown at.
DPI = 200
#: zlib level of the figures' PNG (0-9; :func:`figure_png`).
PNG_COMPRESS = 3
#: Figure sizes (inches) of a full-width and a half-width figure: 1900 and 1100 px.
FULL = (9.5, 3.6)
HALF = (5.5, 4.2)

#: The palette (colour-blind safe, Okabe-Ito) in the order plots use it.
COLORS = ("#0072B2", "#009E73", "#E69F00", "#CC79A7", "#56B4E9", "#D55E00", "#000000")

_RC = {
    "font.size": 10.5,
    "axes.titlesize": 11.5,
    "axes.labelsize": 10.5,
    "xtick.labelsize": 9.5,
    "ytick.labelsize": 9.5,
    "legend.fontsize": 9.5,
    "legend.framealpha": 0.85,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 1.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "figure.dpi": 100,
    "savefig.dpi": DPI,
    "axes.titleweight": "bold",
    "axes.titlelocation": "left",
    "axes.prop_cycle": None,  # set in _pyplot (needs matplotlib's cycler)
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from cycler import cycler

    rc = dict(_RC, **{"axes.prop_cycle": cycler(color=list(COLORS))})
    plt.rcParams.update(rc)
    return plt


def new_figure(nrows=1, ncols=1, size=FULL, **kw):
    """``(fig, axes)`` in the report style; ``size`` in inches (:data:`FULL`, :data:`HALF`)."""
    plt = _pyplot()
    kw.setdefault("squeeze", True)
    fig, axes = plt.subplots(nrows, ncols, figsize=size, layout="constrained", **kw)
    return fig, axes


def png_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` in pixels of PNG bytes (from the IHDR chunk)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    return struct.unpack(">II", data[16:24])


def close_figure(fig) -> None:
    """Release ``fig`` from pyplot (its memory goes with the last reference)."""
    _pyplot().close(fig)


def figure_png(fig) -> bytes:
    """The figure as PNG bytes at :data:`DPI` (the figure is closed).  zlib level
    :data:`PNG_COMPRESS`: the same pixels as the default level 6, about 8 % more bytes, a
    third less time to write (a report's figures dominate ``dsd validate``'s time).  The
    layout is computed once, before (savefig would draw once to lay out, then again): the same
    pixels, 8 % less time."""
    buf = io.BytesIO()
    engine = fig.get_layout_engine()
    if engine is not None:  # lay out once, at the PNG's dpi: savefig would draw twice
        fig.set_dpi(DPI)
        engine.execute(fig)
        fig.set_layout_engine(None)
    fig.savefig(buf, format="png", dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESS})
    close_figure(fig)
    return buf.getvalue()


def figure_html(fig, caption: str, *, alt: str | None = None, src: str | None = None) -> str:
    """``<figure>`` with the PNG (a ``data:`` URI, or ``src`` if given) shown at half its pixel
    size, so it is sharp on a 2x screen and the fonts keep their size on a 1x one.  Inside
    :func:`dsd_fmu.render.rendering` a worker renders it and :func:`page` puts it in place."""
    r = render.active()
    if r is not None:
        mark = r.marker(fig, caption, alt, src)
        close_figure(fig)
        return mark
    return _figure_element(figure_png(fig), caption, alt, src)


def rendering(workers: int | None = None):
    """A block whose figures :func:`figure_html` hands to worker processes and :func:`page`
    puts in place (:func:`dsd_fmu.render.rendering` with this module's ``figure_png``)."""
    return render.rendering(figure_png, _pyplot, workers)


def _figure_element(data: bytes, caption: str, alt: str | None, src: str | None) -> str:
    w, h = png_size(data)
    if src is None:
        src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
    c = html.escape(caption)
    a = html.escape(alt if alt is not None else caption)
    return (
        f'<figure><img alt="{a}" src="{src}" width="{w // 2}" height="{h // 2}">'
        f"<figcaption>{c}</figcaption></figure>"
    )


def eng(v, digits: int = 4, unit: str = "") -> str:
    """``v`` with ``digits`` significant digits: plain from 0.01 to 1e4 (``0.046``, ``1230``),
    else in engineering notation, the exponent a multiple of 3 (``15.99e-6``, ``-185.1e3``);
    ``-`` for None or a non-finite value."""
    if v is None:
        return "-"
    try:
        v = float(v)
    except (TypeError, ValueError):
        return html.escape(str(v))
    if not math.isfinite(v):
        return "-"
    suffix = f" {unit}" if unit else ""
    if v == 0:
        return "0" + suffix
    if 0.01 <= abs(v) < 1e4:  # plain where that reads as well: 0.046, 2.3, 1230
        return _sig(v, digits) + suffix
    e3 = int(math.floor(math.log10(abs(v)) / 3) * 3)
    m = v / 10.0**e3
    if abs(float(_sig(m, digits))) >= 1000:  # 999.99 rounds up to the next exponent
        e3 += 3
        m = v / 10.0**e3
    txt = _sig(m, digits)
    if e3 == 0:
        return txt + suffix
    return f"{txt}e{e3}{suffix}"


def _sig(x: float, digits: int) -> str:
    """``x`` rounded to ``digits`` significant digits in fixed notation (all integer digits
    kept: 100.7 -> ``101`` at 2), trailing zeros dropped."""
    if x == 0:
        return "0"
    dec = max(digits - 1 - int(math.floor(math.log10(abs(x)))), 0)
    txt = f"{round(x, dec):.{dec}f}"
    return txt.rstrip("0").rstrip(".") if "." in txt else txt


def unit_html(unit: str) -> str:
    """A unit for HTML: ``kg m^2`` -> ``kg m&sup2;``; ``1`` (dimensionless) -> ``-``."""
    if unit in ("", "1"):
        return "-" if unit == "1" else ""
    return html.escape(unit).replace("^2", "&sup2;").replace("^3", "&sup3;")


def html_table(rows, columns, *, marks=None, cls="tbl") -> str:
    """A table from dict ``rows``; ``columns`` = ``[(key, header, unit)]``.

    Numbers are written with :func:`eng`, text escaped unless it is :class:`Html`, a
    :class:`Marked` value gets its cell's class; ``marks[i]`` (``"weak"``, ``"bad"``, ``"ok"``
    or None) is the class of row ``i``.  A header with a unit reads ``header (unit)``.
    """
    head = "".join(
        f"<th>{html.escape(h)}" + (f" ({unit_html(u)})" if u else "") + "</th>"
        for _, h, u in columns
    )
    body = []
    for i, r in enumerate(rows):
        mark = marks[i] if marks is not None else None
        cells = "".join(_td(r.get(k)) for k, _, _ in columns)
        body.append(f'<tr class="{mark}">{cells}</tr>' if mark else f"<tr>{cells}</tr>")
    return (
        f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'
    )


def _td(v) -> str:
    if isinstance(v, Marked):
        cls = f' class="{v.cls}"' if v.cls else ""
        return f"<td{cls}>{_cell(v.value)}</td>"
    right = _numeric(v) or isinstance(v, Html)  # markup: numbers as the caller wrote them
    return f"<td>{_cell(v)}</td>" if right else f'<td class="t">{_cell(v)}</td>'


def _numeric(v) -> bool:
    return (
        v is None
        or (isinstance(v, (int, float)) and not isinstance(v, bool))
        or (type(v).__module__ == "numpy")
    )


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)) or type(v).__module__ == "numpy":
        try:
            return eng(float(v))
        except (TypeError, ValueError):
            pass
    return v if isinstance(v, Html) else html.escape(str(v))


class Marked:
    """A table cell with a class: ``Marked(12.3, "bad")`` -> ``<td class="bad">12.3</td>``."""

    def __init__(self, value, cls: str | None):
        self.value, self.cls = value, cls


class Html(str):
    """Text that is already HTML (a table cell is escaped unless it is one of these)."""


def verdict_html(title: str, items) -> str:
    """The box a page opens with: ``items`` = ``[(kind, html_text)]``, kind ``ok``/``bad``/
    ``weak``/``info``."""
    sym = {"ok": "&#10003;", "bad": "&#10007;", "weak": "!", "info": "&#8226;"}
    li = "".join(
        f'<li class="{k}"><span class="sym">{sym.get(k, "")}</span> {t}</li>' for k, t in items
    )
    return (
        f'<section class="verdict" id="verdict"><h2>{html.escape(title)}</h2>'
        f"<ul>{li}</ul></section>"
    )


#: Where a page leaves room for the link back to an index written after it (:func:`link_index`).
INDEX_SLOT = "<!--dsd:index-link-->"


def link_index(page_path, href: str, label: str = "pipeline index") -> None:
    """Put the link back to the index ``href`` into the slot of an already written page."""
    p = Path(page_path)
    text = p.read_text(encoding="utf-8")
    if INDEX_SLOT in text:
        link = f'<a href="{html.escape(href)}">&larr; {html.escape(label)}</a> | '
        p.write_text(text.replace(INDEX_SLOT, link, 1), encoding="utf-8")


CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
 max-width:1180px;margin:1em auto;padding:0 16px;color:#1d1d1d;line-height:1.45;font-size:15px}
h1{font-size:1.55em;margin:0.3em 0 0.4em} h2{font-size:1.25em;border-bottom:1px solid #ccc;
 margin-top:1.6em;padding-bottom:2px} h3{font-size:1.08em;margin-top:1.2em}
nav.top{font-size:0.92em;color:#555;margin-bottom:0.4em} a{color:#0b57a4}
table.tbl{border-collapse:collapse;font-size:0.88em;margin:0.6em 0;max-width:100%}
table.tbl td,table.tbl th{border:1px solid #d6d6d6;padding:3px 7px;text-align:right;
 vertical-align:top} table.tbl th{background:#f3f3f3;font-weight:600;text-align:center}
table.tbl td:first-child,table.tbl th:first-child,table.tbl td.t{text-align:left}
table.tbl td{white-space:nowrap} table.tbl td.t{white-space:normal}
table.tbl td.u{text-align:left}
table.tbl tr.weak td{background:#fff4d6} table.tbl tr.bad td{background:#fde2e2}
table.tbl td.weak{background:#fff4d6} table.tbl td.bad{background:#fde2e2;color:#900}
.wrap{overflow-x:auto;max-width:100%}
figure{margin:0.9em 0} figure img{max-width:100%;height:auto;display:block}
figcaption{font-size:0.9em;color:#444;margin-top:2px}
.ok{color:#06702a} .bad{color:#a40000} .weak{color:#8a5a00}
section.verdict{border:1px solid #c9d6e3;background:#f5f9fc;border-radius:6px;
 padding:0.2em 1em 0.5em;margin:0.8em 0 1.2em} section.verdict h2{border:none;margin-top:0.4em}
section.verdict ul{list-style:none;padding-left:0;margin:0.3em 0}
section.verdict li{margin:0.35em 0;padding-left:1.5em;text-indent:-1.5em}
section.verdict li.ok .sym{color:#06702a} section.verdict li.bad{color:#a40000}
section.verdict li.weak .sym{color:#b07000} section.verdict .sym{display:inline-block;
 width:1.2em;text-indent:0;font-weight:bold}
.grid2{display:grid;grid-template-columns:repeat(auto-fit,minmax(520px,1fr));gap:0 18px}
code{background:#f1f1f1;padding:0 3px;border-radius:3px}
p.small{font-size:0.9em;color:#444}
p.warning{border-left:4px solid #b07000;background:#fff4d6;padding:0.4em 0.8em}
"""


def page(title: str, body, *, nav=(), index_slot: bool = True) -> str:
    """A whole HTML page: ``nav`` = ``[(label, href)]`` on the first line (after the slot for
    the link back to an index), then ``body`` (a string or a list of strings)."""
    links = " | ".join(f'<a href="{html.escape(h)}">{html.escape(lab)}</a>' for lab, h in nav)
    slot = INDEX_SLOT if index_slot else ""
    text = render.resolve(body if isinstance(body, str) else "\n".join(body), _figure_element)
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f'<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
        f'<nav class="top">{slot}{links}</nav>\n{text}\n</body></html>'
    )
