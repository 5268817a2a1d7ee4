"""Method strings: parsing, building, and clear errors."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.sequence import (MPF, SIC, AMuSIC, MethodSpec, MuSIC, SeqSLAM, SingleFrame, build,
                                  from_matrices, parse, replay)
from tests.vpr.sequence.helpers import noisy_diagonal


@pytest.mark.parametrize("text,kind,techniques,params", [
    ("hog", "single", ("hog",), {}),
    ("ap-gem-r101", "single", ("ap-gem-r101",), {}),
    ("sic(hog)", "sic", ("hog",), {}),
    ("sic(hog;K=50;F=10;W=0)", "sic", ("hog",), {"k": 50, "f": 10, "w": 0}),
    ("sic(hog; k=50, refine=true, directions=both)", "sic", ("hog",),
     {"k": 50, "refine": True, "directions": "both"}),
    ("seqslam(sad)", "seqslam", ("sad",), {}),
    ("seqslam(sad;ds=20;vmin=0.9)", "seqslam", ("sad",), {"ds": 20, "vmin": 0.9}),
    ("music(hog,cohog,calc,netvlad)", "music", ("hog", "cohog", "calc", "netvlad"), {}),
    ("music(hog, sad; rule=theta)", "music", ("hog", "sad"), {"rule": "theta"}),
    ("a_music(hog,sad;budget_ms=12.5)", "a_music", ("hog", "sad"), {"budget_ms": 12.5}),
    ("A_MUSIC(hog,sad;E=0.5;P=0.05;error=current)", "a_music", ("hog", "sad"),
     {"e": 0.5, "p": 0.05, "error": "current"}),
    ("a_music(hog,sad;preset=tuned;f=10)", "a_music", ("hog", "sad"), {"preset": "tuned", "f": 10}),
    ("mpf(hog,sad;seq_len=10)", "mpf", ("hog", "sad"), {"seq_len": 10}),
])
def test_parse(text, kind, techniques, params):
    spec = parse(text)
    assert spec == MethodSpec(kind, techniques, params)
    assert parse(str(spec)) == spec  # canonical form parses back


@pytest.mark.parametrize("text,match", [
    ("", "empty"),
    ("foo(hog)", "unknown method 'foo'"),
    ("sic(hog;q=1)", "unknown parameter 'q' for sic"),
    ("seqslam(sad;K=5)", "unknown parameter 'k' for seqslam"),
    ("mpf(a,b;rule=theta)", "unknown parameter 'rule' for mpf"),
    ("sic(hog,sad)", "exactly one technique"),
    ("seqslam()", "needs technique names"),
    ("music(hog,,sad)", "needs technique names"),
    ("music(hog,hog)", "duplicate"),
    ("music(hog;rule=vote)", "bad value for rule"),
    ("sic(hog;k=-3)", "bad value for k"),
    ("sic(hog;k=abc)", "bad value for k"),
    ("sic(hog;refine=maybe)", "bad value for refine"),
    ("sic(hog;k)", "expected key=value"),
    ("sic(hog;k=1;k=2)", "given twice"),
    ("music", "is a method"),
    ("sic(hog", "cannot parse"),
    ("hog sad!", "bad technique name"),
])
def test_parse_errors(text, match):
    with pytest.raises(ValueError, match=match):
        parse(text)


def test_build_every_kind():
    assert isinstance(build("hog", 10), SingleFrame)
    assert isinstance(build("sic(hog)", 10), SIC)
    assert isinstance(build("music(a,b)", 10), MuSIC)
    assert isinstance(build("a_music(a,b)", 10), AMuSIC)
    assert isinstance(build("seqslam(sad)", 10), SeqSLAM)
    assert isinstance(build("mpf(a,b)", 10), MPF)
    m = build("sic(hog;f=7;w=2)", 50)
    assert m.params["f"] == 7 and m.params["w"] == 2
    a = build("a_music(a,b;e=0.9)", 50)
    assert a.E == 0.9 and a.params == {**AMuSIC(["a", "b"], 50).params, "e": 0.9}
    t = build("a_music(a,b;preset=thesis;e=0.9)", 50)
    assert (t.params["w"], t.E, t.params["rule"], t.error) == (3, 0.9, "theta", "theta")
    assert build("music(a,b;preset=thesis)", 50).params["f"] == 20


@pytest.mark.parametrize("kind, techniques", [("sic", "a"), ("music", "a,b"), ("a_music", "a,b")])
def test_one_default_and_the_thesis_preset(kind, techniques):
    """No preset, the deprecated ``preset=tuned`` and the Python constructor are one parameter set;
    ``preset=thesis`` is another (ch. 5.2.3, Table 5.2), and there is no third."""
    names = techniques.split(",")
    ctor = {"sic": lambda: SIC(names[0], 50), "music": lambda: MuSIC(names, 50),
            "a_music": lambda: AMuSIC(names, 50)}[kind]().params
    assert build(f"{kind}({techniques})", 50).params == ctor
    assert build(f"{kind}({techniques};preset=tuned)", 50).params == ctor
    thesis = build(f"{kind}({techniques};preset=thesis)", 50).params
    assert thesis != ctor and (thesis["rule"], thesis["confidence"]) == ("theta", "theta")
    assert thesis["f"] == (25 if kind == "a_music" else 20) and thesis["w"] == (3 if kind == "a_music" else 1)


def test_build_budget_needs_costs():
    with pytest.raises(ValueError, match="cost"):
        build("a_music(a,b;budget_ms=5)", 10)
    a = build("a_music(a,b;budget_ms=5)", 10, costs={"a": 1.0, "b": 9.0, "other": 3.0})
    assert a.budget_ms == 5.0 and a.costs == {"a": 1.0, "b": 9.0}
    with pytest.raises(ValueError, match="E must be"):
        build("a_music(a,b;e=2)", 10)


def test_built_methods_are_interchangeable():
    """Every kind built from its text runs the same replay, and gives what the class built directly
    with the same options gives (so ``spec.build`` adds nothing and drops nothing)."""
    from service.vpr.sequence import MPF, SIC, AMuSIC, MuSIC, SeqSLAM, SingleFrame

    mats = {"a": noisy_diagonal(60, 80, 0.5, seed=1), "b": noisy_diagonal(60, 80, 0.5, seed=2)}
    direct = {"a": SingleFrame("a", 80), "sic(a)": SIC("a", 80), "music(a,b)": MuSIC(["a", "b"], 80),
              "a_music(a,b;f=10)": AMuSIC(["a", "b"], 80, f=10), "seqslam(a)": SeqSLAM("a", 80),
              "mpf(a,b)": MPF(["a", "b"], 80)}
    # measured: single 0.45, SIC / MuSIC / A-MuSIC 1.0, SeqSLAM 0.68, MPF 0.88 (margin 0.1)
    floor = {"a": 0.35, "sic(a)": 0.9, "music(a,b)": 0.9, "a_music(a,b;f=10)": 0.9, "seqslam(a)": 0.58,
             "mpf(a,b)": 0.78}
    for text, same in direct.items():
        r = replay(build(text, 80), from_matrices(mats), 60)
        assert r.matches.shape == (60,) and r.ranked.shape == (60, 10)
        assert np.isfinite(r.confidences).all()
        d = replay(same, from_matrices(mats), 60)
        np.testing.assert_array_equal(r.matches, d.matches)
        np.testing.assert_array_equal(r.confidences, d.confidences)
        rate = float((np.abs(r.matches - np.arange(60)) <= 1).mean())
        assert rate >= floor[text], (text, rate)
