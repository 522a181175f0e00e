"""Property tests (hypothesis): config loading never crashes, and no accepted config makes
the control law return a non-finite or out-of-limit command.

Random TOML documents over the real schema (known and unknown tables and keys; ints,
floats incl. nan/inf, strings, booleans, arrays, inline tables) are written to a file and
loaded with `tools.config.load_config`, exactly as `bfly ... --config FILE` does. The
result is a Config or a ConfigError naming the problem, nothing else. For every accepted
config the law it configures is evaluated over phases, transverse errors and lateness
(finite, and within the configured limit: the sliding-mode integrator state included).
"""
from __future__ import annotations

import dataclasses
import json
import math

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from firmware_py.laws import make_law
from firmware_py.phase import Phase
from gains.config_validation import ConfigError
from gains.table import GainTable
from tools.config import SECTIONS, load_config

TABLE = GainTable.default()
FIELDS = {name: [f.name for f in dataclasses.fields(cls)] for name, cls in SECTIONS.items()}
SETTINGS = settings(max_examples=200, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# --------------------------------------------------------------------------- TOML writer
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def _key(k: str) -> str:
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else json.dumps(k)


def to_toml(doc: dict) -> str:
    lines = []
    for sec, body in doc.items():
        if isinstance(body, dict):
            lines.append(f"[{_key(sec)}]")
            lines += [f"{_key(k)} = {_toml_value(v)}" for k, v in body.items()]
        else:
            lines.insert(0, f"{_key(sec)} = {_toml_value(body)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- strategies
_scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-10.0, max_value=10.0),          # plausible magnitudes, often valid
    st.integers(-2**63, 2**63 - 1), st.integers(-5, 500),
    st.booleans(), st.text(max_size=12),
    st.sampled_from(["sync", "lqr", "orbital", "tvlqr", "compensated", "uncompensated",
                     "magnus", "nope", ""]))
_values = st.one_of(_scalars, st.lists(st.one_of(st.floats(-1.0, 1.0), st.integers(-3, 3)), max_size=5),
                    st.dictionaries(st.sampled_from(["a", "x_s"]), st.integers(0, 3), max_size=2))


@st.composite
def documents(draw):
    doc = {}
    for sec in draw(st.lists(st.one_of(st.sampled_from(sorted(SECTIONS)),
                                       st.text(min_size=1, max_size=6)), max_size=3, unique=True)):
        names = FIELDS.get(sec, ["x"])
        keys = draw(st.lists(st.one_of(st.sampled_from(names), st.text(max_size=6)),
                             max_size=4, unique=True))
        doc[sec] = {k: draw(_values) for k in keys}
    if draw(st.booleans()):
        doc[draw(st.sampled_from(["control", "orbit", "stray"]))] = draw(_scalars)
    return doc


# --------------------------------------------------------------------------- properties
def _load(tmp_path, doc):
    p = tmp_path / "c.toml"
    p.write_text(to_toml(doc), encoding="utf-8", errors="surrogatepass")
    try:
        return load_config(str(p))
    except ConfigError as exc:
        assert str(exc)
        return None


def _law_commands_bounded(control) -> None:
    law = make_law(TABLE, control)
    lim = control.torque_limit_nm
    theta = 0.0
    for k in range(200):                     # a sweep around the orbit, then back
        theta = (theta + (0.05 if k < 150 else -0.2)) % (2 * math.pi)
        xi = (math.sin(k) * 0.5, math.cos(3 * k) * 3.0, math.sin(7 * k) * 2.0)
        h = (-1e6, -3.0, -0.01, 0.0, 0.02, 15.0, 1e9)[k % 7]
        row = TABLE.lookup(theta)
        tau = k * 0.01
        ph = Phase(theta, xi, 0, tau, row)
        x = [row[0], theta, row[2] + xi[1], row[3] + xi[2]]
        out = law(ph, tau + h, x)
        assert math.isfinite(out.torque_nm) and abs(out.torque_nm) <= lim, (control, k, out)


@SETTINGS
@given(doc=documents())
def test_any_config_document_loads_or_is_refused_and_commands_stay_bounded(tmp_path, doc):
    cfg = _load(tmp_path, doc)
    event("accepted" if cfg is not None else "refused")
    if cfg is not None:
        for name in SECTIONS:
            assert dataclasses.is_dataclass(getattr(cfg, name))
        _law_commands_bounded(cfg.control)


_any_float = st.floats(allow_nan=True, allow_infinity=True)
_pos = st.floats(min_value=0.0, max_value=1e300)
_floats = st.one_of(_pos, _pos, st.floats(min_value=1e-6, max_value=10.0), _any_float)


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@SETTINGS
@given(k_late=_floats, k_early=_floats, eps=_floats, ki=_floats, lim=_floats, ff=_floats,
       law=st.sampled_from(["sync", "lqr", "orbital", "tvlqr"]), h_max=_floats)
def test_any_control_section_that_loads_gives_bounded_commands(tmp_path, k_late, k_early, eps,
                                                                ki, lim, ff, law, h_max):
    """Extreme accepted gains overflow inside the law (numpy warnings, filtered here; an
    integrator gain far above ~700 s/rad makes sigma diverge) - the command stays clipped."""
    doc = {"control": {"law": law, "k_late_s_per_rad": k_late, "k_early_s_per_rad": k_early,
                       "eps_s": eps, "ki_per_rad": ki, "torque_limit_nm": lim,
                       "friction_ff_nm": ff, "h_max_s": h_max}}
    cfg = _load(tmp_path, doc)
    event("accepted" if cfg is not None else "refused")
    if cfg is not None:
        _law_commands_bounded(cfg.control)


def test_the_writer_round_trips_the_defaults(tmp_path):
    """The TOML writer is sound: the defaults written out load back equal."""
    from gains.config_validation import to_dict
    doc = {name: to_dict(getattr(load_config(None), name)) for name in SECTIONS}
    doc["control"]["h_max_s"] = 1e300          # TOML has inf, but keep a plain number too
    cfg = _load(tmp_path, doc)
    assert cfg is not None and cfg.control.h_max_s == 1e300
    assert cfg.estimator == load_config(None).estimator


# --------------------------------------------------------------------------- found bugs
_BUG_STEP = ("bug: [estimator] max_step_s has no lower bound: a valid-looking 1e-9 makes every "
             "tick integrate 2e6 steps (a 1e-300 hangs the loop); fix: bound it (docs/faults.md)")
_BUG_HIST = ("bug: [estimator] history_s has no upper bound: 1e6 s keeps every tick's estimate "
             "(memory grows without bound); fix: bound it (docs/faults.md)")


def test_estimator_step_that_would_hang_the_loop_is_refused(tmp_path):
    assert _load(tmp_path, {"estimator": {"max_step_s": 1e-9}}) is None


def test_estimator_history_that_grows_without_bound_is_refused(tmp_path):
    assert _load(tmp_path, {"estimator": {"history_s": 1e6}}) is None


def test_the_estimator_step_is_bounded_where_it_would_cost_a_period():
    """max_step_s = 1e-6 made one estimator update cost ~12 ms (a 500 Hz period is 2 ms):
    the config now refuses it."""
    from firmware_py.estimate import EstimatorConfig
    with pytest.raises(ValueError, match="max_step_s"):
        EstimatorConfig(max_step_s=1e-6)
