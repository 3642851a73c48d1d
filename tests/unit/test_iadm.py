"""IADM, eqs. 11-17, pinned with hand-computed values (Table 1 defaults: a_max = b_max = 1.5,
k = 1, s0 = 2 m, v_free = 25 m/s, dt = 0.1 s) and the edge cases of docs/model.md."""

import math

import pytest

from vehicles.iadm import (
    IADMParams,
    comfort_accel_mps2,
    comfort_decel_mps2,
    dec_speed_mps,
    iadm_step,
    safe_gap_m,
)

P = IADMParams()
DT = 0.1
TANH1 = 0.7615941559557649  # tanh(1)


def test_safe_gap_eq15_adds_closing_speed_only():
    # s0 + v dt + max(0, (v - vf) dt): 2 + 2.0 + 0.5 closing; 2 + 1.5 + 0 opening
    assert safe_gap_m(20.0, 15.0, P, DT) == pytest.approx(4.5, abs=1e-12)
    assert safe_gap_m(15.0, 20.0, P, DT) == pytest.approx(3.5, abs=1e-12)


def test_comfort_terms_eq16_eq17_tanh_and_sign():
    assert comfort_accel_mps2(1.0, P) == pytest.approx(1.5 * TANH1, rel=1e-15)
    assert comfort_decel_mps2(1.0, P) == pytest.approx(-1.5 * TANH1, rel=1e-15)  # b_comf <= 0
    half = IADMParams(aggressiveness=0.5)
    assert comfort_accel_mps2(5.0, half) == pytest.approx(1.5 * 0.9866142981514303, rel=1e-12)
    assert comfort_decel_mps2(1.0, IADMParams(decel_sign="positive")) == pytest.approx(1.5 * TANH1)


def test_step_closing_on_slower_leader_bound_by_v_dec():
    # v = 15, leader 14 m/s at s_fgap = 10 m.
    # s_safe = 2 + 1.5 + 0.1 = 3.6; s_net = 6.4; 16a: x = |14 - 15| = 1
    # a_comf = 1.5 tanh 1; b_comf = -1.5 tanh 1; v_acc = 15 + 0.15 tanh 1
    # v_dec = sqrt(14^2 + 2 * 1.5 tanh 1 * 6.4) = sqrt(196 + 19.2 tanh 1)
    r = iadm_step(15.0, 10.0, 14.0, P, DT)
    assert r.s_safe_m == pytest.approx(3.6, abs=1e-12)
    assert r.s_net_m == pytest.approx(6.4, abs=1e-12)
    assert r.a_comf_mps2 == pytest.approx(1.5 * TANH1, rel=1e-14)
    assert r.v_acc_mps == pytest.approx(15.0 + 0.15 * TANH1, rel=1e-14)
    assert r.v_dec_mps == pytest.approx(math.sqrt(196.0 + 19.2 * TANH1), rel=1e-14)
    assert r.v_dec_mps == pytest.approx(14.51284, abs=1e-5)
    assert r.speed_next_mps == r.v_dec_mps and r.bound == "dec"


def test_equal_speeds_use_gap_argument_eq16b():
    # v = vf = 15, s_fgap = 13.5: s_safe = 3.5, s_net = 10; 16b: x = 10 -> a_comf = 1.5 tanh 10
    r = iadm_step(15.0, 13.5, 15.0, P, DT)
    assert r.a_comf_mps2 == pytest.approx(1.5 * math.tanh(10.0), rel=1e-15)
    assert r.v_acc_mps == pytest.approx(15.15, abs=1e-8)
    assert r.v_dec_mps == pytest.approx(math.sqrt(225.0 + 30.0 * math.tanh(10.0)), rel=1e-14)
    assert r.speed_next_mps == r.v_acc_mps and r.bound == "acc"


def test_exact_equality_switch_and_its_tolerance_alternative():
    # 1e-12 m/s apart: as written 16a applies with x = 1e-12, so the CAV barely accelerates ...
    r = iadm_step(15.0, 13.5, 15.0 + 1e-12, P, DT)
    assert r.v_acc_mps - 15.0 < 1e-12
    # ... with a 0.01 m/s tolerance the gap term 16b applies: a_comf = 1.5 tanh(~10)
    r_tol = iadm_step(15.0, 13.5, 15.0 + 1e-12, IADMParams(speed_equal_tol_mps=0.01), DT)
    assert r_tol.v_acc_mps == pytest.approx(15.15, abs=1e-8)


def test_negative_radicand_readings():
    # v = 10 behind a stopped vehicle 1 m ahead: s_safe = 2 + 1 + 1 = 4, s_net = -3,
    # x = 10, b_comf = -1.5 tanh 10, radicand = 0 - 2 * 1.5 tanh 10 * 3 < 0
    zero = iadm_step(10.0, 1.0, 0.0, P, DT)
    assert zero.s_net_m == pytest.approx(-3.0, abs=1e-12)
    assert zero.v_dec_mps == 0.0 and zero.speed_next_mps == 0.0 and zero.bound == "dec"
    ignore = iadm_step(10.0, 1.0, 0.0, IADMParams(negative_radicand="ignore"), DT)
    assert ignore.v_dec_mps == math.inf
    assert ignore.speed_next_mps == pytest.approx(10.0 + 0.15 * math.tanh(10.0)) and ignore.bound == "acc"
    assert dec_speed_mps(3.0, -1.0, -4.5, P) == 0.0  # 9 - 9 = 0 exactly -> 0, not negative


def test_deceleration_bounded_by_b_max_alternative():
    r = iadm_step(10.0, 1.0, 0.0, IADMParams(decel_limit="b_max"), DT)
    assert r.speed_next_mps == pytest.approx(10.0 - 0.15, abs=1e-12) and r.bound == "decel_limit"


def test_positive_decel_sign_brakes_with_more_gap():
    # Table 1's b_max = -1.5 put into eq. 17 makes b_comf > 0: eq. 13 then lowers v_dec as the
    # gap grows (the inconsistency docs/model.md records). v = vf = 15, s_net = 10:
    r = iadm_step(15.0, 13.5, 15.0, IADMParams(decel_sign="positive"), DT)
    assert r.v_dec_mps == pytest.approx(math.sqrt(225.0 - 30.0 * math.tanh(10.0)), rel=1e-14)
    assert r.speed_next_mps == pytest.approx(13.964240, abs=1e-6) and r.bound == "dec"


def test_free_road_uses_free_flow_speed_and_is_capped_by_it():
    r = iadm_step(10.0, 150.0, None, P, DT)  # nothing detected: v_fspeed = v_free (eq. 7)
    assert r.fspeed_mps == 25.0
    assert r.a_comf_mps2 == pytest.approx(1.5 * math.tanh(15.0), rel=1e-15)
    assert r.speed_next_mps == pytest.approx(10.0 + 0.15 * math.tanh(15.0)) and r.bound == "acc"
    at_free = iadm_step(25.0, 150.0, None, P, DT)
    assert at_free.speed_next_mps == 25.0 and at_free.bound == "free"


def test_constrained_when_dec_binding_alternative():
    # leader 100 m ahead at 21 m/s, v = 20. 'detected': vf = 21, x = 1, v_acc = 20 + 0.15 tanh 1.
    det = iadm_step(20.0, 100.0, 21.0, P, DT)
    assert det.fspeed_mps == 21.0
    assert det.speed_next_mps == pytest.approx(20.0 + 0.15 * TANH1, rel=1e-14)
    # 'dec_binding': v_dec(21) = sqrt(441 + 2 * 1.5 tanh 1 * 96) = 25.7 >= 25: not constrained,
    # so vf = 25, x = 5, v_acc = 20 + 0.15 tanh 5
    alt = iadm_step(20.0, 100.0, 21.0, IADMParams(constrained_when="dec_binding"), DT)
    assert alt.fspeed_mps == 25.0
    assert alt.speed_next_mps == pytest.approx(20.0 + 0.15 * math.tanh(5.0), rel=1e-14)


def test_static_equilibrium_is_a_fixed_point():
    # v = vf = 0 and s_fgap = s_safe = s0: a_comf = 0 (16b, x = 0) and v_dec = 0 (eq. 18)
    r = iadm_step(0.0, 2.0, 0.0, P, DT)
    assert r.a_comf_mps2 == 0.0 and r.speed_next_mps == 0.0


def test_dynamic_equilibrium_is_a_fixed_point():
    # v = vf = 20 and s_fgap = s0 + v dt = 4: s_net = 0, x = 0 -> a_comf = b_comf = 0, v_dec = vf
    r = iadm_step(20.0, 4.0, 20.0, P, DT)
    assert r.s_net_m == pytest.approx(0.0, abs=1e-12)
    assert r.speed_next_mps == pytest.approx(20.0, abs=1e-12)


@pytest.mark.parametrize("field,value", [("aggressiveness", 0), ("max_accel_mps2", -1),
                                         ("standstill_gap_m", -0.1), ("decel_sign", "up")])
def test_params_are_validated(field, value):
    from pydantic import ValidationError

    from vehicles._config import checked

    with pytest.raises(ValidationError) as err:
        checked(IADMParams, **{field: value})
    assert field in str(err.value)


@pytest.mark.parametrize("field,value", [("aggressiveness", 0), ("max_accel_mps2", -1), ("max_accel_mps2", True),
                                         ("standstill_gap_m", -0.1), ("decel_sign", "up"), ("max_decel_mps2", "1")])
def test_params_built_by_hand_are_checked_too(field, value):
    with pytest.raises(ValueError, match=f"IADMParams.{field}: "):
        IADMParams(**{field: value})
    assert IADMParams().aggressiveness == 1.0 and IADMParams(aggressiveness=2).aggressiveness == 2
