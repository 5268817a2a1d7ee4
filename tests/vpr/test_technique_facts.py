"""Facts about a technique live on its class and agree with what the class does.

Every registered technique declares its constructor parameters (defaults and bounds, checked without
building anything), its fit weight, whether it needs a user file, and the image it reads.
"""
from __future__ import annotations

import inspect

import pytest

from service.config import Settings
from service.store import ModelsStore
from service.vpr.images import ImageInput
from service.vpr.techniques import (DEFAULT_TECHNIQUES, TECHNIQUE_NAMES, check_trainable, make_technique,
                                    technique_class, trainable_names)

LIVE = [n for n in TECHNIQUE_NAMES if not technique_class(n).needs_user_file]


def _constructor_names(cls) -> set[str]:
    """The keyword names a class's constructor accepts, following ``**kwargs`` up the hierarchy."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(vars(klass)["__init__"]).parameters
        names |= {n for n, p in params.items() if n != "self" and p.kind is p.POSITIONAL_OR_KEYWORD}
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            break
    return names


@pytest.mark.parametrize("name", TECHNIQUE_NAMES)
def test_the_declared_parameters_are_the_constructors(name):
    cls = technique_class(name)
    accepted = _constructor_names(cls)
    if name == "region_drosonet":
        accepted.discard("n_nets")  # derived from the layout: P regions x Z nets
    assert set(cls.params_spec) == accepted


@pytest.mark.parametrize("name", LIVE)
def test_the_declared_defaults_build_the_default_technique(name):
    cls = technique_class(name)
    defaults = cls.check_params({})
    assert make_technique(name, **defaults).params() == make_technique(name).params()


@pytest.mark.parametrize("name, params, word", [
    ("drosonet", {"n_nets": 3000}, "n_nets must be <= 256"),
    ("voting", {"n_nets": 0}, "n_nets must be >= 1"),
    ("region_drosonet", {"top_k": True}, "top_k must be int"),
    ("region_drosonet", {"grids": [[3, 1]]}, "rows and cols 1, 2 or 4"),
    ("region_drosonet", {"grids": []}, "grids length must be >= 1"),
    ("region_drosonet", {"n_nets": 4}, "unknown parameter(s) n_nets"),
    ("drosonet", {"lr": float("nan")}, "finite"),
    ("drosonet", {"epochs": "10"}, "epochs must be int"),
    ("hog", {"bogus": 1}, "unknown parameter(s) bogus"),
    ("sad", {"mode": "l1"}, "mode must be one of"),
    ("cohog", {"entropy_threshold": 2}, "entropy_threshold must be <= 1"),
    ("cnn", {}, "model_path is required"),
    ("cnn", {"model_path": "m.onnx", "channels": 2}, "channels must be 1 or 3"),
])
def test_parameters_out_of_bounds_are_refused_without_building(name, params, word):
    with pytest.raises(ValueError, match=word.replace("(", r"\(").replace(")", r"\)")):
        technique_class(name).check_params(params)


def test_a_float_parameter_takes_an_int_and_a_given_value_wins():
    p = technique_class("region_drosonet").check_params({"lr": 1, "top_k": 5})
    assert p["lr"] == 1.0 and isinstance(p["lr"], float) and p["top_k"] == 5


def test_training_requests_are_checked_from_the_registry():
    assert check_trainable(["hog", "sad"], {"sad": {"mode": "minmax"}}) == {"hog": {}, "sad": {"mode": "minmax"}}
    for names, params, word in ((["cnn"], {}, "unknown technique"), (["hog", "hog"], {}, "twice"),
                                ([], {}, "no technique"), (["hog"], {"sad": {}}, "not being trained")):
        with pytest.raises(ValueError, match=word):
            check_trainable(names, params)
    assert check_trainable(["cnn"], {"cnn": {"model_path": "m.onnx"}}, user_files=True)


def test_one_default_technique_list_everywhere(tmp_path):
    assert Settings().default_techniques == DEFAULT_TECHNIQUES
    assert inspect.signature(ModelsStore.train_version).parameters["techniques"].default == DEFAULT_TECHNIQUES
    assert trainable_names()[:len(DEFAULT_TECHNIQUES)] == DEFAULT_TECHNIQUES
    assert "cnn" not in trainable_names()


def test_each_technique_declares_the_image_it_reads():
    assert make_technique("region_drosonet").input_spec() == ImageInput(size=(256, 128))
    assert make_technique("drosonet").input_spec() == ImageInput(size=(64, 32))
    assert make_technique("sad").input_spec() == ImageInput(size=(64, 32))
    assert make_technique("hog").input_spec() == ImageInput(size=(512, 512), exact=True)
    assert make_technique("hog", grayscale=False).input_spec().color
    assert make_technique("cohog").input_spec().exact
    weights = {n: technique_class(n).fit_weight for n in TECHNIQUE_NAMES}
    assert weights["region_drosonet"] > weights["voting"] > weights["drosonet"] > weights["hog"]


@pytest.mark.parametrize("name", ["drosonet", "voting", "region_drosonet", "flynet", "droso_tags"])
def test_a_fitted_droso_family_technique_s_own_params_pass_its_checks(name):
    """A technique's params() (what a model file records, what an extend carries over) are accepted
    back by its own parameter checks: the stored projection checksum included."""
    technique = make_technique(name)
    params = technique.params()
    assert "indices_sha" in params
    technique_class(name).check_params(params)
    assert make_technique(name, **params).params() == params
