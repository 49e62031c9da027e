"""Property-based tests of every decoder of what others send the daemon (issue 19, item 7):
MAVLink frames as the link decodes them, zenoh poses in JSON and CDR, commands, the config.
Each input must come out as a valid value (finite, a unit quaternion) or a documented rejection
(a counted reason, a refused command, a ConfigError); the judging is tools/fuzz.py's, which
throws many more inputs of its own at the same targets. Bounded and derandomized: the same
examples on every run, a few seconds in all."""
import dataclasses
import json
import math
import struct

from hypothesis import HealthCheck, given, settings, strategies as st

from relsvc import config as config_mod
from relsvc.io.zenoh import encode_pose_json, encode_pose_stamped
from tools import fuzz as F

BOUNDED = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

floats = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(F.EXTREME)
numbers = floats | st.integers() | st.sampled_from(F.EXTREME_INT)
json_scalars = st.none() | st.booleans() | floats | st.integers(-2**70, 2**70) | st.text(max_size=20)
json_values = st.recursive(json_scalars, lambda c: st.lists(c, max_size=5) | st.dictionaries(
    st.sampled_from(("t_ns", "frame", "p", "q", "cmd", "kind", "params", "x")) | st.text(max_size=5), c,
    max_size=5), max_leaves=25)


def dumps(v) -> bytes:
    return json.dumps(v).encode()       # Python's json writes NaN and Infinity: hostile senders do


@st.composite
def mutated(draw, valid: bytes):
    """A valid encoding truncated, bit-flipped or with bytes spliced in."""
    b = bytearray(valid)
    how = draw(st.sampled_from(("flip", "truncate", "splice", "as_is")))
    if how == "flip":
        for i in draw(st.lists(st.integers(0, len(b) - 1), min_size=1, max_size=4)):
            b[i] ^= 1 << draw(st.integers(0, 7))
    elif how == "truncate":
        b = b[:draw(st.integers(0, len(b)))]
    elif how == "splice":
        i = draw(st.integers(0, len(b)))
        b[i:i] = draw(st.binary(min_size=1, max_size=16))
    return bytes(b)


unit_q = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(v * v for v in q) > 1e-3)
positions = st.lists(st.floats(-100, 100), min_size=3, max_size=3)


def _unit(q):
    n = math.sqrt(sum(v * v for v in q))
    return [v / n for v in q]


@BOUNDED
@given(st.one_of(
    st.binary(max_size=300),
    json_values.map(dumps),
    st.fixed_dictionaries({"t_ns": numbers | st.text(max_size=5), "frame": st.sampled_from(("body", "world", "", 1)),
                           "p": st.lists(numbers, max_size=4), "q": st.lists(numbers, max_size=5)}).map(dumps),
    st.builds(lambda p, q, f, dt: encode_pose_json(F.T_NS - dt, f, p, _unit(q)), positions, unit_q,
              st.sampled_from(("body", "world")), st.integers(-10**9, 10**10)).flatmap(mutated)))
def test_pose_json(buf):
    assert F.pose_json(buf) in (True, False)


@BOUNDED
@given(st.one_of(
    st.binary(max_size=200),
    st.builds(lambda p, q, f: encode_pose_stamped(F.T_NS, f, p, q), st.lists(floats, min_size=3, max_size=3),
              st.lists(floats, min_size=4, max_size=4),
              st.sampled_from(("base_link_frd", "map_ned", "base_link", "map", "nope", ""))),
    st.builds(lambda p, q, f: encode_pose_stamped(F.T_NS, f, p, _unit(q)), positions, unit_q,
              st.sampled_from(("base_link_frd", "map_ned", "odom"))).flatmap(mutated),
    st.builds(lambda n, rest: b"\x00\x01\x00\x00" + struct.pack("<iII", 1, 2, n) + rest,
              st.integers(0, 2**32 - 1), st.binary(max_size=80))))
def test_pose_cdr(buf):
    assert F.pose_cdr(buf) in (True, False)


_mav = F._Mav()


@st.composite
def mavlink_frames(draw):
    cls = draw(st.sampled_from(F.MAV_TYPES))
    payload = draw(st.binary(max_size=cls.unpacker.size))
    src = draw(st.sampled_from((1, 1, 1, 2, 255)))
    frame = F._mav_frame(cls, payload, src, draw(st.sampled_from((1, 1, 0, 190))), draw(st.integers(0, 255)))
    return draw(st.sampled_from((frame, None))) or draw(mutated(frame))


@BOUNDED
@given(st.lists(mavlink_frames() | st.binary(max_size=300), min_size=1, max_size=4).map(b"".join))
def test_mavlink_fields(data):
    assert _mav(data) in (True, False)


_cmd = F._Cmd()


@BOUNDED
@given(st.one_of(
    st.binary(max_size=300),
    json_values.map(dumps),
    st.fixed_dictionaries({"cmd": st.sampled_from(("engage", "disengage", "reference", "x")) | json_scalars,
                           "kind": st.sampled_from(("hold", "circle", "petal", "x")) | json_scalars,
                           "params": st.dictionaries(st.sampled_from(("P_m", "R_d", "radius_m", "period_s", "x")),
                                                     json_values, max_size=4) | json_values}).map(dumps),
    st.dictionaries(st.sampled_from(("cmd", "kind")), st.text(max_size=10), max_size=2)))
def test_commands(req):
    assert _cmd(req) in (True, False)


def _config_keys():
    return {name: [f.name for f in dataclasses.fields(factory())] for name, factory in config_mod.SECTIONS.items()}


KEYS = _config_keys()
toml_values = st.recursive(st.booleans() | floats | st.integers(-2**70, 2**70) | st.text(max_size=20),
                           lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=5), c, max_size=3),
                           max_leaves=20)


@st.composite
def config_dicts(draw):
    d = {}
    for section in draw(st.lists(st.sampled_from(sorted(KEYS) + ["bogus"]), max_size=3, unique=True)):
        keys = KEYS.get(section, ["x"])
        d[section] = draw(st.dictionaries(st.sampled_from(keys + ["bogus"]), toml_values, max_size=3)) \
            if draw(st.booleans()) else draw(toml_values)
    return d


def _from_dict(d) -> bool:
    try:
        cfg = config_mod.from_dict(d)
    except config_mod.ConfigError:
        return False
    bad = [k for k, v in F._numbers(cfg.to_dict(), "") if not math.isfinite(v)]
    assert not bad, f"non-finite values accepted: {bad}"
    return True


@BOUNDED
@given(config_dicts())
def test_config_from_dict(d):
    assert _from_dict(d) in (True, False)


@BOUNDED
@given(st.one_of(st.text(max_size=300), st.builds(F.config_input, st.randoms(use_true_random=False))))
def test_config_text(text):
    assert F.config_text(text) in (True, False)


def test_fuzz_tool_finds_no_crash():
    """tools/fuzz.py's own inputs, a few hundred per decoder, fixed seed."""
    for name in F.INPUTS:
        r = F.fuzz(name, 300, seed=1)
        assert r["crashes"] == 0, (name, r.get("examples"))
        assert 0 < r["rejected"] < r["inputs"], (name, r)      # both outcomes are exercised


def test_what_the_fuzzer_found_is_rejected_cleanly():
    """Each of these once escaped its decoder as another exception (tools/fuzz.py found them)."""
    pose = b'{"t_ns": 1' + b"0" * 400 + b', "frame": "body", "p": [0, 0, 0], "q": [1, 0, 0, 0]}'
    assert F.pose_json(pose) is False                       # OverflowError formatting its age
    assert F._Cmd()(b"[" * 100_000) is False                # RecursionError in json.loads
    assert F.config_text("[controller]\nMbar = " + "[" * 5000 + "1" + "]" * 5000) is False   # RecursionError
    assert F.config_text("[controller]\nrate_hz = " + "9" * 5000) is False                    # int() digit limit
    assert F.config_text("[controller]\nrate_hz = " + "9" * 400) is False                     # OverflowError
    assert F.config_text("[reference.petal]\nperiod_s = " + "9" * 400) is False
