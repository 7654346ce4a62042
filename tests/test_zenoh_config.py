"""Zenoh configuration in layers: the file is the base, flags override only when given, --zenoh-cfg last."""
from __future__ import annotations

import argparse
import json

import pytest

from agent_runtime.contract.zenoh_options import DEFAULT_ROUTER, add_zenoh_arguments, options_from_args
from agent_runtime.transport.zenoh_session import open_session, resolved_layers
from tests.procs import free_port, wait_for


def parse(*argv: str, default_mode: str = "client"):
    ap = argparse.ArgumentParser()
    add_zenoh_arguments(ap, default_mode=default_mode)
    return options_from_args(ap.parse_args(list(argv)))


def as_dict(entries):
    out = {}
    for key, value in entries:
        out[key] = json.loads(value) if value[:1] in "[{\"tf0123456789" else value
    return out


def test_without_a_file_the_defaults_are_a_loopback_client_without_multicast():
    got = as_dict(resolved_layers(parse()))
    # a client keeps trying its router for a bounded time (zenoh's default for a client is a single try)
    assert got == {"mode": "client", "connect/endpoints": [DEFAULT_ROUTER], "listen/endpoints": [],
                   "scouting/multicast/enabled": False,
                   "connect/timeout_ms": {"router": -1, "peer": -1, "client": 30000},
                   "connect/retry": {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}}
    assert as_dict(resolved_layers(parse(default_mode="router")))["listen/endpoints"] == [DEFAULT_ROUTER]


def test_given_flags_win_over_the_role_entries_and_settings_over_both():
    role = [("connect/endpoints", '["tls/bundle:7447"]'), ("mode", '"client"')]
    got = as_dict(resolved_layers(parse("--connect", "tls/10.0.0.9:7447"), role))
    assert got["connect/endpoints"] == ["tls/10.0.0.9:7447"]
    got = as_dict(resolved_layers(parse(), role))
    assert got["connect/endpoints"] == ["tls/bundle:7447"]  # the role's entries beat the defaults


def test_with_a_file_only_given_flags_override_it_and_settings_come_last(tmp_path):
    cfg = tmp_path / "z.json5"
    cfg.write_text('{ mode: "peer" }')
    assert resolved_layers(parse("--zenoh-config", str(cfg))) == []  # the file alone decides
    entries = resolved_layers(parse("--zenoh-config", str(cfg), "--connect", "tcp/10.0.0.1:7447",
                                    "--zenoh-cfg", "connect/endpoints=[\"tcp/10.0.0.2:7447\"]"),
                              role_entries=[("transport/link/tls/enable_mtls", "true")])
    keys = [k for k, _ in entries]
    assert keys == ["transport/link/tls/enable_mtls", "connect/endpoints", "connect/endpoints"]
    assert json.loads(entries[-1][1]) == ["tcp/10.0.0.2:7447"]  # --zenoh-cfg wins


def test_a_bad_setting_is_refused_naming_the_syntax():
    with pytest.raises(SystemExit):
        parse("--zenoh-cfg", "no-equals-sign")


@pytest.mark.timeout(60)
def test_a_config_file_that_sets_mode_and_endpoints_is_obeyed(tmp_path):
    """A router configured only by its file listens where the file says; a client found it there."""
    port = free_port()
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                      "scouting": {"multicast": {"enabled": False}}}))
    client_cfg = tmp_path / "client.json5"
    client_cfg.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                      "scouting": {"multicast": {"enabled": False}}}))
    router = open_session(parse("--zenoh-config", str(router_cfg), default_mode="router"))
    try:
        got = []
        sub = router.declare_subscriber("cfg/test", lambda s: got.append(s.payload.to_bytes()))
        client = open_session(parse("--zenoh-config", str(client_cfg)))
        try:  # put again until it arrives: the first may go out before the router's subscription reached it
            wait_for(lambda: client.put("cfg/test", b"hello") or got, "the client's put at the router", 20)
            assert client.info.routers_zid() == [router.info.zid()]
        finally:
            client.close()
        assert got[0] == b"hello"
        # a flag given on top of the file overrides it: this session connects nowhere the router listens.
        # open() returns with the links to its endpoints made (a peer whose endpoint listens is linked by
        # then), so no link now is none from the file's endpoint; nothing it puts could reach the router
        lonely = open_session(parse("--zenoh-config", str(client_cfg), "--mode", "peer", "--connect",
                                    f"tcp/127.0.0.1:{free_port()}", "--listen", "tcp/127.0.0.1:0"))
        try:
            assert lonely.info.routers_zid() == [] and lonely.info.peers_zid() == []
            assert lonely.info.zid() not in router.info.peers_zid()
        finally:
            lonely.close()
        del sub
    finally:
        router.close()


def test_a_client_retries_its_router_until_it_listens_within_the_connect_timeout():
    """The connect timeout is real: a client started before its router opens once the router listens."""
    import threading

    from agent_runtime.contract.zenoh_options import ZenohOptions
    from agent_runtime.system.processes import free_port
    from agent_runtime.transport.zenoh_session import open_session, router_capacity

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    opened: list = []
    trying = threading.Event()

    def connect() -> None:
        trying.set()
        opened.append(open_session(ZenohOptions(connect=(endpoint,))))
    client = threading.Thread(target=connect)
    client.start()  # no router yet: zenoh's one try would fail at once (below)
    router = None
    try:
        assert trying.wait(timeout=30)
        router = open_session(ZenohOptions(mode="router", connect=(), listen=(endpoint,)), router_capacity(4))
        client.join(timeout=30)
        assert opened and not client.is_alive()
        assert opened[0].info.routers_zid()  # linked to the router
    finally:
        for s in opened + ([router] if router else []):
            s.close()


def test_a_router_is_sized_for_its_clients():
    assert dict(router_capacity_entries(10)) == {"transport/unicast/accept_pending": "100"}
    assert dict(router_capacity_entries(300)) == {"transport/unicast/accept_pending": "316"}


def router_capacity_entries(n):
    from agent_runtime.transport.zenoh_session import router_capacity

    return router_capacity(n)


def test_with_a_single_try_a_client_without_its_router_fails_at_once():
    """What the runtime's default replaces: zenoh's own client default, one try."""
    import pytest

    from agent_runtime.contract.zenoh_options import ZenohOptions
    from agent_runtime.system.processes import free_port
    from agent_runtime.transport.zenoh_session import open_session

    one_try = (("connect/timeout_ms", '{"router": -1, "peer": -1, "client": 0}'),)
    with pytest.raises(ConnectionError, match="Unable to connect"):
        open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{free_port()}",), settings=one_try))



def test_a_liveliness_query_answered_by_more_tokens_than_zenohs_reply_fifo_ends_and_keeps_at_most_its_room():
    """600 tokens answer (zenoh's default reply FIFO holds 256, and a full one blocked ``get`` for ever: the
    256-agent start stalled so): ``ask_liveliness`` ends with every token it has room for, and with a ring
    of 100 (a flood of strangers' tokens) it ends too, with 100 of them."""
    import threading

    from agent_runtime.contract import keys
    from agent_runtime.contract.zenoh_options import ZenohOptions
    from agent_runtime.system.processes import free_port
    from agent_runtime.transport.zenoh_session import ask_liveliness, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", connect=(), listen=(endpoint,)))
    owner = open_session(ZenohOptions(connect=(endpoint,)))
    askers = []
    wanted = {keys.alive_key("big", i, "d1") for i in range(1, 601)}

    def new_asker():
        """Like an agent: a session whose liveliness subscriber (with history) has every token."""
        asker = open_session(ZenohOptions(connect=(endpoint,)))
        askers.append(asker)
        seen: set[str] = set()
        asker.liveliness().declare_subscriber(keys.tokens_all("big"), lambda s: seen.add(str(s.key_expr)),
                                              history=True)
        wait_for(lambda: seen >= wanted, "the asker's subscriber has every token", 60)
        return asker
    try:
        tokens = [owner.liveliness().declare_token(k) for k in sorted(wanted)]
        asker = new_asker()
        answers: dict[int, list[list[str]]] = {2000: [], 100: []}

        def ask(room: int) -> None:  # in a thread: a regression blocks here, and the test says so instead of hanging
            answers[room].append([str(s.key_expr) for s in ask_liveliness(asker, keys.tokens_all("big"), 2.0, room)])
        for room in (2000, 100):
            for _ in range(5):  # zenoh answers a query with fewer tokens now and then: a few tries
                caller = threading.Thread(target=ask, args=(room,), daemon=True)
                caller.start()
                caller.join(60)
                assert not caller.is_alive(), f"ask_liveliness with room for {room} blocked its caller"
                if len(answers[room][-1]) == min(room, 600):
                    break
                if not answers[room][-1]:  # a session whose every query zenoh 1.10 answered with nothing (1 run in
                    asker = new_asker()  # 20 here, five tries in a row): the next try asks from a new one
        for room, tries in answers.items():
            assert all(len(a) <= room and len(set(a)) == len(a) and set(a) <= wanted for a in tries), room
            assert max(map(len, tries)) == min(room, 600), (room, [len(a) for a in tries])
        for t in tokens:
            t.undeclare()
    finally:
        for s in (*askers, owner, router):
            s.close()


def test_a_large_run_gets_a_longer_lease_unless_one_was_given_and_zenoh_takes_it():
    from agent_runtime.launch.launcher import LARGE_LEASE, LARGE_RUN, LEASE_KEY, large_run_zenoh

    small = parse()
    assert large_run_zenoh(small, LARGE_RUN - 1) is small
    large = large_run_zenoh(small, LARGE_RUN)
    assert as_dict(resolved_layers(large))[LEASE_KEY] == LARGE_LEASE == 30000
    given = parse("--zenoh-cfg", f"{LEASE_KEY}=12000")
    assert large_run_zenoh(given, 256) is given  # the user's lease is kept
    from agent_runtime.transport.zenoh_session import make_config

    assert json.loads(make_config(large).get_json(LEASE_KEY)) == LARGE_LEASE  # a key zenoh knows


def test_an_agent_hands_zenohs_pools_to_one_thread_unless_zenoh_runtime_is_set():
    from agent_runtime.transport.zenoh_session import AGENT_ZENOH_RUNTIME, use_agent_threads

    env: dict[str, str] = {}
    assert use_agent_threads(env) == AGENT_ZENOH_RUNTIME and env == {"ZENOH_RUNTIME": AGENT_ZENOH_RUNTIME}
    for pool in ("acc", "tx", "rx", "net"):  # every pool zenoh runs, handed over
        assert f"{pool}: (handover: app)" in AGENT_ZENOH_RUNTIME
    mine = {"ZENOH_RUNTIME": "(rx: (worker_threads: 4))"}
    assert use_agent_threads(mine) == "(rx: (worker_threads: 4))" and mine == {"ZENOH_RUNTIME": "(rx: (worker_threads: 4))"}
