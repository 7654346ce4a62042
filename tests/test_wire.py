"""The wire format: what is accepted, and the one reason given for each rejection."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from agent_runtime import keys, wire
from agent_runtime.control_law import LocalDynamics, consensus_input
from agent_runtime.errors import WireError

ENV = wire.Envelope("run-1", "0123456789abcdef")
NEIGH = frozenset({2, 4})


def stage(**over):
    msg = {"v": 1, "run": ENV.run, "dig": ENV.digest, "from": 2, "k": 7, "s": 3, "z": [0.25]}
    msg.update(over)
    return msgpack.packb(msg)


def test_a_valid_stage_message_round_trips_exactly():
    z = [0.1 + 0.2, -1e-300, 12345.678901234567]
    msg = wire.unpack_stage(wire.pack_stage(ENV, 2, 11, 2, z), ENV, key_sender=2, in_neighbours=NEIGH, m=3)
    assert (msg.sender, msg.step, msg.stage) == (2, 11, 2)
    assert msg.z == z  # float64 bits survive msgpack


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\x00", "malformed msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a msgpack map"),
    (stage(v=2), "schema version 2, expected 1"),
    (stage(run="run-2"), "run id 'run-2', expected 'run-1'"),
    (stage(dig="ffffffffffffffff"), "scenario digest"),
    (stage(**{"from": 3}), "sender 3 is not an in-neighbour"),
    (stage(**{"from": 4}), "sender 4 does not match the key of agent 2"),
    (stage(z=[math.nan]), "non-finite"),
    (stage(z=[-math.inf]), "non-finite"),
    (stage(z=[1.0, 2.0]), "has 2 values, expected 1"),
    (stage(z=["1.0"]), "must be a list of floats"),
    (stage(k="7"), "field 'k' must be an integer"),
    (stage(s=4), "out of range"),
    (stage(k=-5), "out of range"),
])
def test_each_bad_stage_message_gets_its_reason(payload, reason):
    with pytest.raises(WireError) as info:
        wire.unpack_stage(payload, ENV, key_sender=2, in_neighbours=NEIGH, m=1)
    assert reason in str(info.value)


def test_hello_has_no_values_and_step_minus_one():
    msg = wire.unpack_stage(wire.pack_stage(ENV, 2, wire.HELLO_STEP, 0, []), ENV, key_sender=2,
                            in_neighbours=NEIGH, m=1)
    assert msg.step == wire.HELLO_STEP and msg.z == []


def test_telemetry_round_trip_and_checks():
    payload = wire.pack_telemetry(ENV, 4, 50, [0.5, 0.51], [1.0, 2.0, 3.0, 4.0], [0.0] * 4, [1.0] * 4,
                                  None, None)
    batch = wire.unpack_telemetry(payload, ENV, key_sender=4, m_of={4: 2})
    assert batch.k0 == 50 and batch.y == [1.0, 2.0, 3.0, 4.0] and batch.V is None
    with pytest.raises(WireError, match="has 4 values, expected 2"):
        wire.unpack_telemetry(payload, ENV, key_sender=4, m_of={4: 1})
    with pytest.raises(WireError, match="not an agent of this scenario"):
        wire.unpack_telemetry(payload, ENV, key_sender=4, m_of={1: 2})


def test_keys_are_built_in_one_place():
    assert keys.z_key("r", 3) == "consensus/r/z/3"
    assert keys.parse_alive(keys.alive_key("r", 12, "abc")) == (12, "abc")
    assert keys.parse_alive("consensus/r/ready/3") is None
    with pytest.raises(ValueError, match="one chunk"):
        keys.check_run_id("a/b")


def test_consensus_input_is_the_laplacian_row():
    """v_i = (1/w_i) sum_j a_ij (z_j - z_i), equal to -(W^-1 L z)_i computed from the matrix."""
    rng = np.random.default_rng(3)
    z = rng.normal(size=4)
    a = np.array([[0, 1.5, 0, 2.0], [0.5, 0, 1, 0], [0, 2, 0, 0.25], [1, 0, 3, 0]])
    L = np.diag(a.sum(axis=1)) - a
    w = np.array([1.0, 2.0, 0.5, 4.0])
    expected = -(L @ z) / w
    for i in range(4):
        terms = [(a[i, j], np.array([z[j]])) for j in range(4) if a[i, j] != 0]
        v = consensus_input(np.array([z[i]]), terms, w[i])
        assert v[0] == pytest.approx(expected[i], rel=1e-14, abs=1e-15)


def test_local_dynamics_survive_the_trip_from_the_design_process():
    from agent_runtime.design import DesignOptions, design_agent
    from agent_runtime.plant import make_plant

    plant = make_plant("3", [[0, 1, 0], [-1, 0, 1], [2, 0, 1]], [0, 1, 1], [0, 0, 1])
    for controller in ("state", "output"):
        d = LocalDynamics.from_design(3, plant, design_agent(plant, DesignOptions(controller=controller)))
        back = LocalDynamics.from_dict(msgpack.unpackb(msgpack.packb(d.to_dict())))
        for name in ("M", "N", "C", "Cu", "Du", "X", "P"):
            np.testing.assert_array_equal(getattr(back, name), getattr(d, name))
        assert (back.c_hat, back.gamma, back.controller) == (d.c_hat, d.gamma, controller)
