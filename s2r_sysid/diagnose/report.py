"""Markdown and HTML reports of compare and diagnose, with the same content.

``write_report(out_dir, title=..., summary_rows=..., sections=...)`` writes
``<stem>.md`` and ``<stem>.html``. The HTML is self-contained (inline CSS, no script, no
external resource) except the PNG figures, which both files reference by paths relative
to ``out_dir``. All text is plain: Markdown table cells are escaped, HTML is escaped.

Builders turn results into sections: ``where_section`` (a ``WhereResult`` or its JSON),
``ranking_section`` (the ``effects`` list of ``s2r-diagnosis/1``), ``shrink_section``
(held-out error after each step), ``compare_section`` (a ``CompareResult``), and
``diagnosis_report`` writes the whole diagnosis report from an ``s2r-diagnosis/1`` doc.
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from s2r_sysid.errors import S2RError
from s2r_sysid.outputs import write_text


@dataclass(frozen=True)
class Figure:
    """A PNG and its caption. ``path``: absolute, or existing from the working folder
    (made relative to the report), else taken as relative to the report folder."""

    path: Path
    caption: str = ""

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))


@dataclass(frozen=True)
class Table:
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]

    def __post_init__(self):
        h = tuple(str(x) for x in self.headers)
        rows = tuple(tuple(_cell(x) for x in r) for r in self.rows)
        for i, r in enumerate(rows):
            if len(r) != len(h):
                raise S2RError(f"report table row {i + 1} has {len(r)} cells, the header {len(h)}")
        object.__setattr__(self, "headers", h)
        object.__setattr__(self, "rows", rows)


@dataclass(frozen=True)
class Section:
    """One report section: paragraphs, then bullets, then a table, then figures.
    ``table`` may be a ``Table`` or ``(headers, rows)``; figures ``Figure``s or paths."""

    title: str
    paragraphs: tuple[str, ...] = ()
    table: Table | None = None
    figures: tuple[Figure, ...] = ()
    bullets: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "paragraphs", tuple(str(p) for p in self.paragraphs))
        object.__setattr__(self, "bullets", tuple(str(b) for b in self.bullets))
        t = self.table
        if t is not None and not isinstance(t, Table):
            headers, rows = t
            t = Table(tuple(headers), tuple(tuple(r) for r in rows))
        object.__setattr__(self, "table", t)
        object.__setattr__(self, "figures", tuple(f if isinstance(f, Figure) else Figure(f) for f in self.figures))


def _cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return _num(v)
    return str(v)


def _num(v: float | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}g}"


def _rel(fig: Figure, out_dir: Path) -> str:
    p = fig.path
    if p.is_absolute() or p.exists():
        p = Path(os.path.relpath(p.resolve(), out_dir.resolve()))
    return p.as_posix()


# --- writers ------------------------------------------------------------------------------


def _md_escape(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _markdown(title: str, summary: Table | None, sections: Sequence[Section], out_dir: Path) -> str:
    lines = [f"# {_md_escape(title)}", ""]

    def table(t: Table):
        lines.append("| " + " | ".join(_md_escape(h) for h in t.headers) + " |")
        lines.append("|" + "|".join(" --- " for _ in t.headers) + "|")
        for r in t.rows:
            lines.append("| " + " | ".join(_md_escape(c) for c in r) + " |")
        lines.append("")

    if summary is not None:
        table(summary)
    for s in sections:
        lines += [f"## {_md_escape(s.title)}", ""]
        for p in s.paragraphs:
            lines += [" ".join(p.split()), ""]
        if s.bullets:
            lines += [f"- {' '.join(b.split())}" for b in s.bullets]
            lines.append("")
        if s.table is not None:
            table(s.table)
        for f in s.figures:
            alt = _md_escape(f.caption or f.path.stem).replace("[", "(").replace("]", ")")
            lines.append(f"![{alt}]({quote(_rel(f, out_dir))})")
            if f.caption:
                lines.append(f"*{_md_escape(f.caption)}*")
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:980px;margin:2em auto;
padding:0 1em;color:#1b1b1b;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #ddd;padding-bottom:.3em}
h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #eee;padding-bottom:.2em}
table{border-collapse:collapse;margin:.8em 0;font-size:.92em}
th,td{border:1px solid #ccc;padding:.3em .6em;text-align:left;vertical-align:top}
th{background:#f3f3f3}
tr:nth-child(even) td{background:#fafafa}
figure{margin:1em 0}
figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.88em;color:#555}
"""


def _html(title: str, summary: Table | None, sections: Sequence[Section], out_dir: Path) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{e(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>", f"<h1>{e(title)}</h1>"]

    def table(t: Table):
        out.append("<table>")
        out.append("<thead><tr>" + "".join(f"<th>{e(h)}</th>" for h in t.headers) + "</tr></thead>")
        out.append("<tbody>")
        for r in t.rows:
            out.append("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>")
        out.append("</tbody></table>")

    if summary is not None:
        table(summary)
    for s in sections:
        out.append(f"<h2>{e(s.title)}</h2>")
        for p in s.paragraphs:
            out.append(f"<p>{e(p)}</p>")
        if s.bullets:
            out.append("<ul>" + "".join(f"<li>{e(b)}</li>" for b in s.bullets) + "</ul>")
        if s.table is not None:
            table(s.table)
        for f in s.figures:
            src = e(quote(_rel(f, out_dir)), quote=True)
            alt = e(f.caption or f.path.stem, quote=True)
            cap = f"<figcaption>{e(f.caption)}</figcaption>" if f.caption else ""
            out.append(f'<figure><img src="{src}" alt="{alt}">{cap}</figure>')
    out += ["</body>", "</html>"]
    return "\n".join(out) + "\n"


def write_report(out_dir, *, title: str, summary_rows: Sequence[tuple[str, object]] = (),
                 sections: Sequence[Section] = (), stem: str = "report") -> tuple[Path, Path]:
    """Write ``<stem>.md`` and ``<stem>.html`` into ``out_dir``: the title, a key-figures
    table (``summary_rows``: ``(label, value)``) and the sections; returns both paths."""
    d = Path(out_dir)
    if not stem or any(c in stem for c in "/\\"):
        raise S2RError(f"report name {stem!r} must be a plain file name")
    d.mkdir(parents=True, exist_ok=True)
    summary = (Table(("key figure", "value"), tuple((str(k), _cell(v)) for k, v in summary_rows))
               if summary_rows else None)
    md = d / f"{stem}.md"
    ht = d / f"{stem}.html"
    write_text(md, _markdown(title, summary, list(sections), d))
    write_text(ht, _html(title, summary, list(sections), d))
    return md, ht


# --- section builders ---------------------------------------------------------------------


def _where_doc(where) -> Mapping:
    return where.to_json() if hasattr(where, "to_json") else where


def where_section(where, *, title: str = "Where the gap lies", figures: Sequence = (),
                  max_findings: int | None = 8, intro: str | None = None, lead: Sequence[str] = ()) -> Section:
    """Findings (strongest first; ``max_findings=None``: all), the error by state and the
    regime table of a where breakdown (``WhereResult`` or its ``to_json()``); ``lead``:
    paragraphs before the summary one."""
    d = _where_doc(where)
    st = d["by_state"]
    para = intro if intro is not None else (
        f"Model {d.get('model') or '?'} (effects: {', '.join(d.get('effects') or []) or 'none'}) on "
        f"{d['windows']} windows of {d['window_s']:.3g} s ({d['nodes']} nodes). "
        f"x RMSE {_num(st['x']['rmse'] * 1000 if st['x']['rmse'] is not None else None)} mm "
        f"(NRMSE {_num(st['x']['nrmse'])}), θ RMSE "
        f"{_num(st['theta']['rmse'] * 1000 if st['theta']['rmse'] is not None else None)} mrad "
        f"(NRMSE {_num(st['theta']['nrmse'])}).")
    findings = d.get("findings", [])
    bullets = tuple(f["text"] for f in (findings if max_findings is None else findings[:max_findings])) or (
        "no finding stands out",)
    rows = []
    for name, r in d["by_regime"].items():
        rows.append((name, f"{(r['share'] or 0) * 100:.0f}%", _num(r["ratio_x"], 2), _num(r["ratio_theta"], 2),
                     _num(r.get("accel_ratio_x"), 2), _num(r.get("accel_ratio_theta"), 2)))
    table = Table(("regime", "nodes", "x error ×", "θ error ×", "x accel. mismatch ×", "θ accel. mismatch ×"),
                  tuple(rows))
    return Section(title, tuple(lead) + (para,), table, tuple(figures), bullets)


def ranking_section(effects: Sequence[Mapping], *, title: str = "Which effect causes it",
                    paragraphs: Sequence[str] = ()) -> Section:
    """The ranking table of ``s2r-diagnosis/1`` ``effects`` (most important first):
    effect, selected, fitted parameters (with ``std`` when given as ``params_std``),
    held-out error without and with it, the paired test's ``p`` (when the effects carry
    ``p_value``) and the change."""
    with_p = any("p_value" in eff for eff in effects)
    rows = []
    for i, eff in enumerate(effects, 1):
        stds = eff.get("params_std") or {}
        parts = []
        for k, v in (eff.get("params") or {}).items():
            sd = stds.get(k)
            parts.append(f"{k} = {_num(v)}" + (f" ± {_num(sd, 2)}" if sd is not None else ""))
        wo, wi = eff.get("heldout_error_without"), eff.get("heldout_error_with")
        gain = (f"{(wi / wo - 1) * 100:+.1f}%"
                if isinstance(wo, (int, float)) and isinstance(wi, (int, float)) and wo else "–")
        p = (_num(eff.get("p_value"), 2),) if with_p else ()
        rows.append((str(i), str(eff.get("name", "?")), "yes" if eff.get("selected") else "no",
                     "; ".join(parts) or "–", _num(wo), _num(wi)) + p + (gain,))
    headers = ("rank", "effect", "selected", "fitted parameters", "held-out error without", "with") + (
        ("p",) if with_p else ()) + ("change",)
    return Section(title, tuple(paragraphs), Table(headers, tuple(rows)))


def shrink_section(steps: Sequence[tuple[str, float]], *, title: str = "How far it shrinks",
                   figures: Sequence = (), paragraphs: Sequence[str] = ()) -> Section:
    """Held-out error before and after each step (``[(label, error), ...]``, the first the
    base model), with the step and cumulative shrink."""
    rows = []
    base = steps[0][1] if steps else None
    prev = None
    for label, err in steps:
        step = (f"{(1 - err / prev) * 100:.1f}%" if prev and err is not None else "–")
        cum = (f"{(1 - err / base) * 100:.1f}%" if base and err is not None else "–")
        rows.append((str(label), _num(err), step, cum))
        prev = err
    paras = tuple(paragraphs)
    if not paras and len(steps) >= 2 and base:
        last = steps[-1][1]
        paras = (f"The held-out error falls from {_num(base)} to {_num(last)}, "
                 f"{(1 - last / base) * 100:.0f}% of the gap explained.",)
    return Section(title, paras, Table(("step", "held-out error", "step shrink", "cumulative shrink"), tuple(rows)),
                   tuple(figures))


def compare_section(result, *, title: str = "Models against the real data", figures: Sequence = ()) -> Section:
    """A ``CompareResult`` as a table: RMSE and fit % per model at every horizon."""
    rows = []
    for m in result.models:
        for h, rx, rt, fx, ft in zip(m.horizons_s, m.rmse_x, m.rmse_theta, m.fit_x, m.fit_theta):
            rows.append((m.name, f"{h:g}", _num(rx * 1000), _num(rt * 1000), _num(fx, 3), _num(ft, 3)))
    para = (f"{result.n_windows} windows of {result.window_s:g} s from {len(result.logs)} log(s); initial state "
            f"fitted to the first {result.n_init} frames; ranking at {result.reference_horizon_s:g} s: "
            f"{', '.join(result.ranking)}.")
    return Section(title, (para,), Table(("model", "horizon s", "x RMSE mm", "θ RMSE mrad", "x fit %", "θ fit %"),
                                         tuple(rows)), tuple(figures))


def arx_section(arx: Mapping, *, final_error=None,
                title: str = "Against a black-box ARX predictor") -> Section:
    """The ``arx`` key of ``s2r-diagnosis/1``: what the data alone can predict, against the
    final and base models at each horizon on the same held-out windows."""
    if "error" in arx:
        return Section(title, (str(arx.get("note", "")), f"The ARX was not fitted: {arx['error']}"))
    models = arx.get("models") or []
    desc = "; ".join(f"na={m['na']}, nb={m['nb']}, lambda={m['lambda']:g}, {m['coefficients']} coefficients"
                     for m in models[:3])
    paras = [str(arx.get("note", "")) + ".",
             f"ARX per fold: {desc}. Held-out NRMSE: ARX {_num(arx.get('heldout_error'), 4)}, final model "
             f"{_num(final_error, 4)}."]
    rows = []
    for i, h in enumerate(arx.get("horizons_s") or []):
        fin, base = arx.get("final") or {}, arx.get("base") or {}
        rows.append((f"{h:g}", _num(arx["rmse_x"][i] * 1000), _num(fin["rmse_x"][i] * 1000),
                     _num(base["rmse_x"][i] * 1000), _num(arx["rmse_theta"][i] * 1000),
                     _num(fin["rmse_theta"][i] * 1000), _num(base["rmse_theta"][i] * 1000),
                     *(_num(d.get("rmse_theta_circle", [math.nan] * (i + 1))[i] * 1000) for d in (arx, fin))))
    paras.append("θ on the circle: each θ error wrapped to half a turn, so a pole predicted a whole turn "
                 "ahead counts where it is (see compare).")
    return Section(title, tuple(paras), Table(("horizon s", "ARX x mm", "final x mm", "base x mm", "ARX θ mrad",
                                                "final θ mrad", "base θ mrad", "ARX θ circle mrad",
                                                "final θ circle mrad"), tuple(rows)))


def diagnosis_steps(doc: Mapping) -> list[tuple[str, float]]:
    """``[(label, held-out error), ...]`` of an ``s2r-diagnosis/1`` doc: the base model,
    then every significant step (``+ effect``, ``- effect`` for a removal)."""
    he = doc.get("heldout_error") or {}
    base = doc.get("base", "rigid")
    out = [("base" + ("" if base == "rigid" else f" ({base})"), he.get("baseline"))]
    for st in doc.get("steps") or []:
        if st.get("significant"):
            sign = "-" if st.get("action") == "remove" else "+"
            out.append((f"{sign} {st['best']}", st["candidates"][st["best"]]["heldout_error_with"]))
    return out


def _short_list(paths: Sequence, n: int = 6) -> str:
    return ", ".join(Path(str(p)).name for p in paths[:n]) + (" ..." if len(paths) > n else "")


def diagnosis_report(out_dir, doc: Mapping, *, remaining=None, steps: Sequence[tuple[str, float]] | None = None,
                     figures: Mapping[str, Sequence] | None = None, title: str = "s2r-sysid diagnosis",
                     summary_rows: Sequence[tuple[str, object]] | None = None,
                     notes: Sequence[str] = ()) -> tuple[Path, Path]:
    """The diagnosis report from an ``s2r-diagnosis/1`` doc (what ``s2r-sysid diagnose
    --report`` writes): key figures, where the gap lies (``doc["where"]``), the ranking
    (``doc["effects"]``, with the selection rule of ``doc["criterion"]``), how far it
    shrinks (``steps``; default ``diagnosis_steps(doc)`` when the doc has its ``steps``,
    else base -> final), what remains (``remaining``, default ``doc["remaining"]``: the
    where breakdown of the final model), the method (``doc["metric"]``) and figures
    (``figures``: ``{"where"|"ranking"|"shrink"|"remaining"|"other": [paths]}``)."""
    figs = {k: list(v) for k, v in (figures or {}).items()}
    he = doc.get("heldout_error") or {}
    base, final = he.get("baseline"), he.get("final")
    effects = list(doc.get("effects") or [])
    selected = [e["name"] for e in effects if e.get("selected")]
    rows = list(summary_rows) if summary_rows is not None else []
    if summary_rows is None:
        if doc.get("logs"):
            rows.append(("logs", _short_list(doc["logs"])))
        if doc.get("heldout"):
            rows.append(("held-out data", doc["heldout"]))
        if doc.get("base"):
            rows.append(("base model", doc["base"]))
        if isinstance(doc.get("horizon_s"), (int, float)):
            rows.append(("horizon", f"{doc['horizon_s']:g} s"))
        rows += [("held-out error, base model", _num(base, 4)), ("held-out error, final model", _num(final, 4))]
        if isinstance(base, (int, float)) and isinstance(final, (int, float)) and base:
            rows.append(("shrink", f"{(1 - final / base) * 100:.1f}%"))
        rows.append(("effects selected", ", ".join(selected) or "none"))
        if doc.get("explained_by_conflict"):
            rows.append(("named by a prior conflict", ", ".join(doc["explained_by_conflict"])))
        for k in ("error_metric", "heldout_logs"):
            if doc.get(k):
                v = doc[k]
                rows.append((k.replace("_", " "), _short_list(v) if isinstance(v, list) else v))
    sections = []
    if notes:
        sections.append(Section("Notes", tuple(notes)))
    if doc.get("where"):
        conflicts = tuple(c["text"] for c in doc.get("conflicts") or () if c.get("text"))
        sections.append(where_section(doc["where"], figures=figs.get("where", ()), max_findings=None, lead=conflicts + (
            "Breakdown of the base model's held-out error (regimes, frequency bands, residual whiteness and "
            "residual-to-command correlation, as MATLAB's resid):",)))
    rule = (doc.get("criterion") or {}).get("rule")
    paragraphs = ["Every candidate effect, selected or not, most important first. Errors are held-out NRMSE."]
    if rule:
        paragraphs.append("Every catalogue effect was added to the current model in turn, refitted on the training "
                          f"data and scored on the held-out windows; the best one was kept if {rule}.")
    sections.append(ranking_section(effects, paragraphs=paragraphs))
    if figs.get("ranking"):
        sections[-1] = Section(sections[-1].title, sections[-1].paragraphs, sections[-1].table,
                               tuple(figs["ranking"]))
    if steps is not None:
        st = list(steps)
    elif doc.get("steps") is not None and base is not None:
        st = diagnosis_steps(doc)
    else:
        st = ([("base", base), ("final: " + (" + ".join(selected) or "no effect"), final)]
              if base is not None and final is not None else [])
    if st:
        sections.append(shrink_section(st, figures=figs.get("shrink", ())))
    remaining = remaining if remaining is not None else doc.get("remaining")
    if remaining is not None:
        sections.append(where_section(remaining, title="What remains unexplained", figures=figs.get("remaining", ()),
                                      max_findings=None, lead=("The same breakdown for the final model:",)))
    if doc.get("arx"):
        sections.append(arx_section(doc["arx"], final_error=final))
    if doc.get("metric"):
        method = [str(doc["metric"]) + "."]
        if isinstance(doc.get("horizon_s"), (int, float)):
            method.append(f"Held-out horizon {doc['horizon_s']:g} s.")
        sections.append(Section("Method", tuple(method)))
    if figs.get("other"):
        sections.append(Section("Figures", (), None, tuple(figs["other"])))
    return write_report(out_dir, title=title, summary_rows=rows, sections=sections)
