"""Config types of channel.models: validation (errors name the field), formulas, file loading."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydantic import ValidationError

from channel.models import (
    DropsBernoulli,
    DropsEmpirical,
    DropsGilbertElliott,
    LatencyConstant,
    LatencyEmpirical,
    LatencyGamma,
    LatencyLognormal,
    LatencyNormal,
    LatencyUniform,
    LinkModel,
    PdrConstant,
    PdrLogistic,
    PdrTable,
    draw_latency_s,
    latency_sampler,
    latency_sequence,
    empirical_mean_burst_len,
    gamma_shape_scale,
    ge_transition_probs,
    lognormal_mu_sigma,
    pdr_at,
)
from channel.seeding import Purpose, rng_for


def _errors(exc_info) -> list[tuple[tuple, str]]:
    return [(tuple(e["loc"]), e["msg"]) for e in exc_info.value.errors()]


def _assert_names(exc_info, field: str) -> None:
    """The error's loc contains ``field`` or its message names it."""
    errs = _errors(exc_info)
    assert any(field in loc or field in msg for loc, msg in errs), errs


# ------------------------------------------------------------------------------------- defaults


def test_defaults_are_the_papers_ideal_link():
    m = LinkModel()
    assert m.range_m == 300.0
    assert m.pdr == PdrConstant(value=1.0)
    assert m.drops == DropsBernoulli()
    assert m.latency == LatencyConstant(value_s=0.1)
    assert m.reorder is False
    assert m.outages_s == ()


def test_built_from_plain_dicts_like_yaml():
    data = {
        "range_m": 250,
        "pdr": {"kind": "table", "distance_m": [0, 100, 200], "pdr": [1, 0.9, 0.5]},
        "drops": {"kind": "gilbert_elliott", "mean_burst_len": 3},
        "latency": {"kind": "lognormal", "mean_s": 0.1, "std_s": 0.03},
        "reorder": True,
        "outages_s": [[10, 12.5], [30, 31]],
    }
    m = LinkModel(**data)
    assert m == LinkModel(
        range_m=250.0,
        pdr=PdrTable(distance_m=(0.0, 100.0, 200.0), pdr=(1.0, 0.9, 0.5)),
        drops=DropsGilbertElliott(mean_burst_len=3.0),
        latency=LatencyLognormal(mean_s=0.1, std_s=0.03),
        reorder=True,
        outages_s=((10.0, 12.5), (30.0, 31.0)),
    )
    assert isinstance(m.pdr.distance_m, tuple)
    hash(m)  # frozen and hashable
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.range_m = 1.0  # type: ignore[misc]


# ------------------------------------------------------------------------------------------ PDR


def test_pdr_constant():
    assert pdr_at(PdrConstant(value=0.8), 0.0) == 0.8
    assert pdr_at(PdrConstant(value=0.8), 1e4) == 0.8


def test_pdr_table_interpolates_and_clamps():
    t = PdrTable(distance_m=(10.0, 100.0, 200.0), pdr=(1.0, 0.9, 0.5))
    assert pdr_at(t, 0.0) == 1.0  # clamped below the first point
    assert pdr_at(t, 10.0) == 1.0
    assert pdr_at(t, 55.0) == pytest.approx(0.95)  # halfway 10..100
    assert pdr_at(t, 100.0) == pytest.approx(0.9)
    assert pdr_at(t, 150.0) == pytest.approx(0.7)  # halfway 100..200
    assert pdr_at(t, 175.0) == pytest.approx(0.6)
    assert pdr_at(t, 200.0) == 0.5
    assert pdr_at(t, 5000.0) == 0.5  # clamped above the last point
    single = PdrTable(distance_m=(50.0,), pdr=(0.7,))
    assert pdr_at(single, 0.0) == pdr_at(single, 50.0) == pdr_at(single, 900.0) == 0.7


def test_pdr_logistic_values():
    m = PdrLogistic(d50_m=150.0, slope_per_m=0.05, max_pdr=0.95)
    assert pdr_at(m, 150.0) == pytest.approx(0.475)  # d50 gives max_pdr / 2
    # exp(slope * (d - d50)) = 3  ->  pdr = max_pdr / 4
    assert pdr_at(m, 150.0 + math.log(3.0) / 0.05) == pytest.approx(0.95 / 4)
    assert pdr_at(m, 150.0 - math.log(3.0) / 0.05) == pytest.approx(0.95 * 3 / 4)
    assert pdr_at(m, 0.0) == pytest.approx(0.95 / (1 + math.exp(-7.5)))
    assert pdr_at(m, 1e7) == 0.0  # no overflow far away
    assert pdr_at(PdrLogistic(d50_m=100.0, slope_per_m=1.0), 100.0) == 0.5  # max_pdr default 1


# -------------------------------------------------------------------------------- derived params


def test_lognormal_and_gamma_parameter_conversion():
    mu, sigma = lognormal_mu_sigma(LatencyLognormal(mean_s=0.1, std_s=0.03))
    assert sigma**2 == pytest.approx(math.log(1 + 0.09))
    assert mu == pytest.approx(math.log(0.1) - sigma**2 / 2)
    # the log-normal's own mean and variance
    assert math.exp(mu + sigma**2 / 2) == pytest.approx(0.1)
    assert (math.exp(sigma**2) - 1) * math.exp(2 * mu + sigma**2) == pytest.approx(0.03**2)
    shape, scale = gamma_shape_scale(LatencyGamma(mean_s=0.1, std_s=0.05))
    assert shape == pytest.approx(4.0)
    assert scale == pytest.approx(0.025)


def test_ge_mean_burst_parametrisation():
    p, r = ge_transition_probs(DropsGilbertElliott(mean_burst_len=3.0), 0.8)
    assert r == pytest.approx(1 / 3)
    assert p == pytest.approx((1 / 3) * 0.2 / 0.8)
    assert p / (p + r) == pytest.approx(0.2)  # stationary loss = 1 - pdr
    p, r = ge_transition_probs(DropsGilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25), 0.1)
    assert (p, r) == (0.05, 0.25)  # explicit: the PDR is ignored
    assert empirical_mean_burst_len(
        DropsEmpirical(burst_len=(1, 2, 5), prob=(0.5, 0.3, 0.2))
    ) == pytest.approx(2.1)


# ----------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"pdr": {"kind": "constant", "value": 1.5}}, "value"),
        ({"pdr": {"kind": "constant", "value": -0.1}}, "value"),
        ({"pdr": {"kind": "nope"}}, "pdr"),
        ({"pdr": {"value": 0.5}}, "pdr"),  # no kind
        ({"pdr": {"kind": "table", "distance_m": [0, 0], "pdr": [1, 1]}}, "distance_m"),
        ({"pdr": {"kind": "table", "distance_m": [0, 100], "pdr": [1]}}, "pdr"),
        ({"pdr": {"kind": "table", "distance_m": [-1, 100], "pdr": [1, 1]}}, "distance_m"),
        ({"pdr": {"kind": "table", "distance_m": [], "pdr": []}}, "distance_m"),
        ({"pdr": {"kind": "table", "distance_m": [0, 100], "pdr": [1, 1.2]}}, "pdr"),
        ({"pdr": {"kind": "logistic", "d50_m": 0, "slope_per_m": 0.1}}, "d50_m"),
        ({"pdr": {"kind": "logistic", "d50_m": 100, "slope_per_m": 0}}, "slope_per_m"),
        ({"pdr": {"kind": "logistic", "d50_m": 100, "slope_per_m": 0.1, "max_pdr": 0}},
         "max_pdr"),
        ({"latency": {"kind": "constant", "value_s": -0.1}}, "value_s"),
        ({"latency": {"kind": "normal", "mean_s": -0.1, "std_s": 0.01}}, "mean_s"),
        ({"latency": {"kind": "normal", "mean_s": 0.1, "std_s": -0.01}}, "std_s"),
        ({"latency": {"kind": "uniform", "low_s": -0.1, "high_s": 0.1}}, "low_s"),
        ({"latency": {"kind": "uniform", "low_s": 0.2, "high_s": 0.1}}, "high_s"),
        ({"latency": {"kind": "lognormal", "mean_s": 0, "std_s": 0.1}}, "mean_s"),
        ({"latency": {"kind": "gamma", "mean_s": 0.1, "std_s": 0}}, "std_s"),
        ({"latency": {"kind": "empirical", "samples_s": [0.1, -0.2]}}, "samples_s"),
        ({"latency": {"kind": "empirical", "samples_s": []}}, "samples_s"),
        ({"drops": {"kind": "gilbert_elliott", "mean_burst_len": 0.5}}, "mean_burst_len"),
        ({"drops": {"kind": "gilbert_elliott", "p_good_to_bad": 0, "p_bad_to_good": 0.5}},
         "p_good_to_bad"),
        ({"drops": {"kind": "gilbert_elliott", "p_good_to_bad": 0.1, "p_bad_to_good": 1.5}},
         "p_bad_to_good"),
        ({"drops": {"kind": "gilbert_elliott", "p_good_to_bad": 0.1, "p_bad_to_good": 0.5,
                    "loss_bad": 1.1}}, "loss_bad"),
        ({"drops": {"kind": "empirical", "burst_len": [0, 2], "prob": [0.5, 0.5]}}, "burst_len"),
        ({"drops": {"kind": "empirical", "burst_len": [2, 1], "prob": [0.5, 0.5]}}, "burst_len"),
        ({"drops": {"kind": "empirical", "burst_len": [1, 2], "prob": [0.5, 0.4]}}, "prob"),
        ({"drops": {"kind": "empirical", "burst_len": [1, 2], "prob": [1.0]}}, "prob"),
        ({"drops": {"kind": "empirical", "burst_len": [1, 2], "prob": [1.5, -0.5]}}, "prob"),
        ({"range_m": 0}, "range_m"),
        ({"range_m": float("nan")}, "range_m"),
        ({"range_m": float("inf")}, "range_m"),
        ({"outages_s": [[5, 5]]}, "outages_s"),
        ({"outages_s": [[6, 5]]}, "outages_s"),
        ({"outages_s": [[-1, 5]]}, "outages_s"),
        ({"outages_s": [[1, 2, 3]]}, "outages_s"),
        ({"reorder": "maybe"}, "reorder"),
        ({"rnage_m": 100}, "rnage_m"),  # unknown keys are errors
    ],
)
def test_bad_values_raise_validation_error_naming_the_field(kwargs, field):
    with pytest.raises(ValidationError) as exc_info:
        LinkModel(**kwargs)
    _assert_names(exc_info, field)
    # the top-level key is always the first element of the loc
    top = next(iter(kwargs))
    assert all(loc and loc[0] == top for loc, _ in _errors(exc_info))


def test_loc_of_nested_field_error():
    with pytest.raises(ValidationError) as exc_info:
        LinkModel(latency={"kind": "normal", "mean_s": -1.0, "std_s": 0.0})
    (loc, msg), = _errors(exc_info)
    # pydantic puts the discriminator tag between the field and the sub-field
    assert loc == ("latency", "normal", "mean_s")
    assert "greater than or equal to 0" in msg


def test_direct_construction_errors_name_the_field():
    with pytest.raises(ValidationError) as e:
        PdrConstant(value=1.5)
    assert _errors(e)[0][0] == ("value",)
    with pytest.raises(ValidationError) as e:
        LatencyConstant(value_s=-0.01)
    assert _errors(e)[0][0] == ("value_s",)
    with pytest.raises(ValidationError) as e:
        DropsGilbertElliott(mean_burst_len=0.5)
    assert _errors(e)[0][0] == ("mean_burst_len",)
    with pytest.raises(ValidationError) as e:
        LatencyUniform(low_s=0.3, high_s=0.2)
    assert _errors(e)[0][0] == ("high_s",)
    with pytest.raises(ValidationError) as e:
        PdrTable(distance_m=(0.0, 10.0), pdr=(1.0,))
    assert _errors(e)[0][0] == ("pdr",)
    with pytest.raises(ValidationError) as e:
        LinkModel(outages_s=((3.0, 1.0),))
    assert _errors(e)[0][0] == ("outages_s",)
    with pytest.raises(ValidationError):
        PdrConstant(0.5)  # type: ignore[misc]  # fields are keyword-only


def test_gilbert_elliott_needs_exactly_one_parametrisation():
    with pytest.raises(ValidationError) as e:
        DropsGilbertElliott(mean_burst_len=3.0, p_good_to_bad=0.1, p_bad_to_good=0.2)
    _assert_names(e, "mean_burst_len")
    _assert_names(e, "p_good_to_bad")
    with pytest.raises(ValidationError) as e:
        DropsGilbertElliott(mean_burst_len=3.0, loss_good=0.1)
    _assert_names(e, "loss_good")
    with pytest.raises(ValidationError) as e:
        DropsGilbertElliott()
    _assert_names(e, "mean_burst_len")
    _assert_names(e, "p_bad_to_good")
    with pytest.raises(ValidationError) as e:
        DropsGilbertElliott(p_good_to_bad=0.1)
    _assert_names(e, "p_bad_to_good")
    with pytest.raises(ValidationError) as e:
        LinkModel(drops={"kind": "gilbert_elliott", "mean_burst_len": 2,
                         "p_good_to_bad": 0.1, "p_bad_to_good": 0.5})
    assert _errors(e)[0][0][0] == "drops"
    _assert_names(e, "mean_burst_len")
    # both fine on their own
    DropsGilbertElliott(mean_burst_len=1.0)
    DropsGilbertElliott(p_good_to_bad=0.1, p_bad_to_good=0.5, loss_good=0.01, loss_bad=0.9)


def test_infeasible_burst_models_with_constant_pdr_rejected():
    # p = r (1 - pdr) / pdr = 0.5 * 0.8 / 0.2 = 2 > 1
    with pytest.raises(ValidationError) as e:
        LinkModel(pdr=PdrConstant(value=0.2), drops=DropsGilbertElliott(mean_burst_len=2.0))
    assert _errors(e)[0][0] == ("drops",)
    _assert_names(e, "mean_burst_len")
    with pytest.raises(ValidationError) as e:
        LinkModel(pdr=PdrConstant(value=0.0), drops=DropsGilbertElliott(mean_burst_len=50.0))
    _assert_names(e, "mean_burst_len")
    # boundary: mean_burst_len = (1 - pdr) / pdr = 4 gives p = 1: feasible
    LinkModel(pdr=PdrConstant(value=0.2), drops=DropsGilbertElliott(mean_burst_len=4.0))
    # q = (1 - pdr) / (mean_burst * pdr) = 0.7 / (2.1 * 0.3) > 1
    table = DropsEmpirical(burst_len=(1, 2, 5), prob=(0.5, 0.3, 0.2))
    with pytest.raises(ValidationError) as e:
        LinkModel(pdr=PdrConstant(value=0.3), drops=table)
    assert _errors(e)[0][0] == ("drops",)
    _assert_names(e, "burst_len")
    LinkModel(pdr=PdrConstant(value=0.7), drops=table)
    # distance-dependent PDR: accepted (clamped at run time)
    LinkModel(pdr=PdrLogistic(d50_m=100.0, slope_per_m=0.1), drops=table)
    LinkModel(pdr=PdrLogistic(d50_m=100.0, slope_per_m=0.1),
              drops=DropsGilbertElliott(mean_burst_len=2.0))
    # explicit GE ignores the PDR
    LinkModel(pdr=PdrConstant(value=0.0),
              drops=DropsGilbertElliott(p_good_to_bad=0.1, p_bad_to_good=0.5))


# ------------------------------------------------------------------------------ empirical latency


def _write(path, text: str) -> str:
    path.write_text(text, encoding="utf-8")
    return str(path)


def test_empirical_latency_from_csv(tmp_path):
    f = _write(tmp_path / "lat.csv", "seq,latency_s\n1,0.1\n2,\n3,NaN\n4,0.25\n5, 0.3 \n")
    m = LatencyEmpirical(file=f)
    assert m.samples.tolist() == [0.1, 0.25, 0.3]  # blank and NaN cells are skipped
    with pytest.raises(ValueError):
        m.samples[0] = 1.0  # read-only
    # the samples are kept: drawing works after the file is gone
    (tmp_path / "lat.csv").unlink()
    draws = draw_latency_s(m, rng_for(0, "t"), 100)
    assert set(draws.tolist()) <= {0.1, 0.25, 0.3}
    assert draw_latency_s(m, rng_for(0, "t")) in (0.1, 0.25, 0.3)
    inline = LatencyEmpirical(samples_s=(0.2, 0.3))
    assert inline.samples.tolist() == [0.2, 0.3]


@pytest.mark.parametrize(
    "text, needle",
    [
        (None, "cannot read"),  # missing file
        ("", "empty"),
        ("seq,delay\n1,0.1\n", "latency_s"),
        ("latency_s\n\n", "no latency_s samples"),
        ("latency_s\nnan\n", "no latency_s samples"),
        ("latency_s\n0.1\n-0.2\n", "line 3"),
        ("latency_s\n0.1\nabc\n", "not a number"),
        ("latency_s\ninf\n", ">= 0"),
    ],
)
def test_bad_empirical_file_names_file(tmp_path, text, needle):
    path = tmp_path / "lat.csv"
    if text is not None:
        _write(path, text)
    with pytest.raises(ValidationError) as e:
        LinkModel(latency={"kind": "empirical", "file": str(path)})
    (loc, msg), = _errors(e)
    assert loc == ("latency", "empirical", "file")
    assert needle in msg and str(path) in msg


def test_empirical_latency_needs_exactly_one_source(tmp_path):
    f = _write(tmp_path / "lat.csv", "latency_s\n0.1\n")
    with pytest.raises(ValidationError) as e:
        LatencyEmpirical(file=f, samples_s=(0.1,))
    _assert_names(e, "file")
    _assert_names(e, "samples_s")
    with pytest.raises(ValidationError) as e:
        LatencyEmpirical()
    _assert_names(e, "file")


def test_draw_latency_s_shapes():
    rng = rng_for(1, "shapes")
    for model in (
        LatencyConstant(value_s=0.05),
        LatencyUniform(low_s=0.01, high_s=0.02),
        LatencyNormal(mean_s=0.0, std_s=0.01),
        LatencyLognormal(mean_s=0.1, std_s=0.0),
        LatencyGamma(mean_s=0.1, std_s=0.01),
        LatencyEmpirical(samples_s=(0.1,)),
    ):
        one = draw_latency_s(model, rng)
        assert type(one) is float and one >= 0.0
        many = draw_latency_s(model, rng, 1000)
        assert isinstance(many, np.ndarray) and many.shape == (1000,)
        assert (many >= 0.0).all()
        assert draw_latency_s(model, rng, 0).shape == (0,)
    assert draw_latency_s(LatencyLognormal(mean_s=0.1, std_s=0.0), rng) == pytest.approx(0.1)


@pytest.mark.parametrize("latency", [
    {"kind": "constant", "value_s": 0.3},
    {"kind": "uniform", "low_s": 0.004, "high_s": 0.2},
    {"kind": "normal", "mean_s": 0.01, "std_s": 0.05},  # many negatives are redrawn
    {"kind": "lognormal", "mean_s": 0.1, "std_s": 0.05},
    {"kind": "gamma", "mean_s": 0.05, "std_s": 0.04},
    {"kind": "empirical", "samples_s": [0.011, 0.013, 0.012, 0.047, 0.2]},
])
def test_vectorised_draws_are_the_links_scalar_draws(latency):
    # one dispatch on the kind: n draws at once are the numbers n scalar draws (what Link does) give
    model = LinkModel(latency=latency).latency
    draw = latency_sampler(model)
    rng = rng_for(5, Purpose.LINK_LATENCY, "a", "b")
    expected = np.array([draw(rng) for _ in range(2000)])
    assert np.array_equal(latency_sequence(model, rng_for(5, Purpose.LINK_LATENCY, "a", "b"), 2000), expected)
    assert np.array_equal(draw_latency_s(model, rng_for(5, Purpose.LINK_LATENCY, "a", "b"), 2000), expected)
    with pytest.raises(TypeError):
        latency_sampler(LinkModel())


def test_json_dump_round_trips(tmp_path):
    # the scenario runner writes the resolved model (model_dump(mode="json")) and may reload it
    from pydantic import TypeAdapter

    f = _write(tmp_path / "lat.csv", "latency_s\n0.01\n0.02\n")
    adapter = TypeAdapter(LinkModel)
    for model in (
        LinkModel(),
        LinkModel(pdr=PdrConstant(value=0.8), drops=DropsGilbertElliott(mean_burst_len=3.0),
                  latency=LatencyEmpirical(file=f), outages_s=((1.0, 2.0),)),
        LinkModel(pdr=PdrTable(distance_m=(0.0, 100.0), pdr=(1.0, 0.5)),
                  drops=DropsGilbertElliott(p_good_to_bad=0.1, p_bad_to_good=0.5, loss_good=0.01),
                  latency=LatencyEmpirical(samples_s=(0.1, 0.2))),
        LinkModel(drops=DropsEmpirical(burst_len=(1, 4), prob=(0.75, 0.25)),
                  latency=LatencyGamma(mean_s=0.02, std_s=0.01), reorder=True),
    ):
        data = adapter.dump_python(model, mode="json")
        assert adapter.validate_python(data) == model
        assert LinkModel(**data) == model
