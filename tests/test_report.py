"""Report writer (Markdown + self-contained HTML) and the diagnose plots."""

from __future__ import annotations

import json
import re

import pytest

from s2r_sysid.diagnose import plots
from s2r_sysid.identify.model import gymnasium_rig_model
from s2r_sysid.diagnose.report import (
    Section,
    compare_section,
    diagnosis_report,
    ranking_section,
    shrink_section,
    where_section,
    write_report,
)
from s2r_sysid.diagnose.where import analyse_where
from s2r_sysid.errors import S2RError
from s2r_sysid.identify.score import window_errors
from s2r_sysid.identify.windows import make_windows
from tests.conftest import TRUTH, simulate_episode

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def where_result():
    eps = [simulate_episode(dict(TRUTH, latency=0.04), ("latency",), seed=50 + s, index=s, source=f"r{s}.mcap",
                            duration=8.0, noise=(2e-4, 1e-3)) for s in range(2)]
    model = gymnasium_rig_model(eps)
    w = make_windows(eps, window_s=0.5)
    err = window_errors(w, model.values, model.active)
    return analyse_where(w, err, values=model.values, effects=model.effects, label="rigid <base>")


def test_write_report_escapes_and_links(tmp_path):
    fig = plots.shrink_chart([("base", 0.5), ("+ latency", 0.2), ("+ cart_viscous", 0.1)], tmp_path / "f" / "s.png")
    assert fig.read_bytes()[:8] == PNG
    sections = [
        Section("Where <the> gap lies", paragraphs=("x & θ: <script>alert(1)</script>",),
                table=(("a|b", "c"), [("1", "<b>2</b>")]), figures=[fig], bullets=("one & two",)),
        Section("Plain", paragraphs=("nothing else",)),
    ]
    md, html = write_report(tmp_path / "rep", title="Diagnosis & <test>", summary_rows=[("error", 0.123456)],
                            sections=sections)
    h = html.read_text(encoding="utf-8")
    m = md.read_text(encoding="utf-8")
    assert "<script>" not in h and "&lt;script&gt;" in h and "&lt;b&gt;2&lt;/b&gt;" in h
    assert "<title>Diagnosis &amp; &lt;test&gt;</title>" in h
    assert 'src="../f/s.png"' in h and "(../f/s.png)" in m
    assert not re.search(r"(href|src)=\"(https?:)?//", h) and "<link" not in h and "<script" not in h
    assert "<style>" in h and "<table>" in h and "<li>one &amp; two</li>" in h
    assert "| a\\|b | c |" in m and "| error | 0.123 |" in m
    assert m.startswith("# Diagnosis & <test>") and "## Where <the> gap lies" in m
    with pytest.raises(S2RError, match="cells"):
        Section("bad", table=(("a", "b"), [("1",)]))


def test_where_figures_and_sections(where_result, tmp_path):
    paths = plots.where_figures(where_result, tmp_path, prefix="base")
    assert len(paths) == 4 and all(p.read_bytes()[:8] == PNG for p in paths)
    # the JSON form works as well
    p = plots.regime_bars(json.loads(json.dumps(where_result.to_json())), tmp_path / "r.png")
    assert p.is_file()
    sec = where_section(where_result, figures=paths)
    assert sec.bullets and sec.bullets[0] == where_result.findings[0].text
    assert sec.table.headers[0] == "regime" and len(sec.table.rows) == len(where_result.regimes)
    effects = [
        {"name": "latency", "selected": True, "params": {"latency": 0.041}, "params_std": {"latency": 0.002},
         "heldout_error_without": 0.5, "heldout_error_with": 0.1},
        {"name": "deadband", "selected": False, "params": {"deadband": 0.0}, "heldout_error_without": 0.1,
         "heldout_error_with": 0.099},
    ]
    rk = ranking_section(effects)
    assert rk.table.rows[0][1] == "latency" and rk.table.rows[0][2] == "yes" and "±" in rk.table.rows[0][3]
    assert rk.table.rows[0][-1] == "-80.0%"
    sh = shrink_section([("base", 0.5), ("+ latency", 0.1)])
    assert sh.table.rows[-1][-1] == "80.0%" and "80%" in sh.paragraphs[0]


def test_diagnosis_report(where_result, tmp_path):
    doc = {"format": "s2r-diagnosis/1", "heldout_error": {"baseline": 0.5, "final": 0.1},
           "effects": [{"name": "latency", "selected": True, "params": {"latency": 0.04},
                        "heldout_error_without": 0.5, "heldout_error_with": 0.1}],
           "where": where_result.to_json(), "horizon_s": 0.5}
    fig = plots.shrink_chart([("base", 0.5), ("+ latency", 0.1)], tmp_path / "shrink.png")
    md, html = diagnosis_report(tmp_path, doc, remaining=where_result, figures={"shrink": [fig]})
    m = md.read_text(encoding="utf-8")
    for title in ("Where the gap lies", "Which effect causes it", "How far it shrinks", "What remains unexplained"):
        assert f"## {title}" in m
    assert "effects selected | latency" in m and "![" in m and "(shrink.png)" in m
    h = html.read_text(encoding="utf-8")
    assert "rigid &lt;base&gt;" in h and 'src="shrink.png"' in h


def test_compare_section(tmp_path):
    from s2r_sysid.diagnose.compare import compare_models

    eps = [simulate_episode(seed=60, duration=6.0, source="c.mcap")]
    res = compare_models(eps, (gymnasium_rig_model(eps),), horizons=(0.1, 0.5, 1.0))
    sec = compare_section(res)
    assert len(sec.table.rows) == 3 and sec.table.rows[0][0] == "gymnasium_rig"
    md, _ = write_report(tmp_path, title="compare", sections=[sec], stem="compare")
    assert md.name == "compare.md" and "gymnasium_rig" in md.read_text(encoding="utf-8")


def _diagnosis(where_result):
    """A small real ``Diagnosis`` (hand-made selection, real where breakdown)."""
    import numpy as np

    from s2r_sysid.diagnose.diagnose import Diagnosis, _ranking
    from s2r_sysid.diagnose.select import (
        Alternative,
        CandidateScore,
        Evaluation,
        Selection,
        SelectionCriterion,
        Step,
    )
    from s2r_sysid.effects import default_catalogue

    cat = default_catalogue()

    def key(*names):
        return tuple(n for n in cat.names if n in names)

    def ev(effects, err, **vals):
        v = {**cat.nominal().with_effects(effects).to_dict(), **vals}
        return Evaluation(effects, (v,), ({n: 0.002 for n in vals},), np.zeros((1, 2)), np.ones((1, 2)), err)

    evals = {(): ev((), 0.5), key("latency"): ev(key("latency"), 0.1, latency=0.041),
             key("deadband"): ev(key("deadband"), 0.45), key("latency", "deadband"): ev(key("latency", "deadband"),
                                                                                      0.099, latency=0.04)}
    steps = (Step((), 0.5, {"latency": CandidateScore(0.1, 0.8, 1e-5), "deadband": CandidateScore(0.45, 0.1, 0.2)},
                  "latency", True),
             Step(key("latency"), 0.1, {"deadband": CandidateScore(0.099, 0.01, 0.4)}, "deadband", False))
    sel = Selection(evals[()], evals[key("latency")], steps, evals, np.ones(2), (), SelectionCriterion(), 0.5, False,
                    {"latency": {"motor_lag": Alternative(0.11, 0.3)}})
    return Diagnosis(sel, _ranking(sel, cat), where_result, where_result, "rigid", ("logs/r0.mcap",), (), 1.0)


def test_diagnose_command_report_is_the_builders(where_result, tmp_path, monkeypatch):
    """``diagnose --report`` (write_diagnosis_report) writes through diagnosis_report and
    the section builders, on the diagnosis' own s2r-diagnosis/1 doc; its content (rule,
    p values, steps, method, key figures) is all there."""
    from s2r_sysid.diagnose import report
    from s2r_sysid.diagnose.diagnose import write_diagnosis_report

    d = _diagnosis(where_result)
    doc = d.to_json()
    assert doc["steps"][0]["candidates"]["latency"] == {"heldout_error_with": 0.1, "improvement": 0.8,
                                                        "p_value": 1e-5}
    assert doc["alternatives"] == {"latency": {"motor_lag": {"heldout_error": 0.11, "p_value": 0.3, "nested": False}}}
    calls = []
    real = report.diagnosis_report

    def spy(out_dir, doc, **kw):
        calls.append(doc)
        return real(out_dir, doc, **kw)

    monkeypatch.setattr(report, "diagnosis_report", spy)
    # the base model's where figures are drawn; the final model's (the same function on
    # the same breakdown here) are named but not drawn: four PNGs less
    real_where, drawn = plots.where_figures, []

    def where_figures(where, out_dir, *, prefix):
        drawn.append(prefix)
        if prefix == "where_base":
            return real_where(where, out_dir, prefix=prefix)
        return [out_dir / f"{prefix}_{k}.png" for k in ("regimes", "bands", "correlations", "horizon")]

    monkeypatch.setattr(plots, "where_figures", where_figures)
    md, html = write_diagnosis_report(d, tmp_path / "rep")
    assert len(calls) == 1 and calls[0]["format"] == "s2r-diagnosis/1"
    assert drawn == ["where_base", "where_final"]
    assert all((tmp_path / "rep" / f"where_base_{k}.png").read_bytes()[:8] == PNG
               for k in ("regimes", "bands", "correlations", "horizon"))
    m = md.read_text(encoding="utf-8")
    for title in ("Where the gap lies", "Which effect causes it", "How far it shrinks", "What remains unexplained",
                  "Method"):
        assert f"## {title}" in m
    assert "kept if improvement >= 5% of the held-out NRMSE and p < 0.01" in m
    assert "| rank | effect | selected | fitted parameters | held-out error without | with | p | change |" in m
    assert "| 1 | latency | yes | latency = 0.041 ± 0.002 | 0.5 | 0.1 | 1e-05 | -80.0% |" in m
    assert "| + latency | 0.1 |" in m and "| base | 0.5 |" in m
    assert "| held-out data | 2-fold by episode |" not in m and "| held-out data | 0-fold by episode |" in m
    assert "| logs | r0.mcap |" in m and "| base model | rigid |" in m and "| horizon | 0.5 s |" in m
    assert "The same breakdown for the final model:" in m and "as MATLAB's resid" in m
    assert "held-out NRMSE: per held-out window" in m
    assert (tmp_path / "rep" / "shrink.png").is_file() and "(shrink.png)" in m
    assert 'src="where_base_regimes.png"' in html.read_text(encoding="utf-8")
