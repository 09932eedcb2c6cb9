"""The Zenoh config merge (hardware_bridge/zenoh_config.py) and `umm certs init` (hardware_bridge/certs.py).

In-process: the merge rule key by key (the file wins, our defaults fill the rest, ZENOH_CONFIG honoured, the flag
beats it), a real session opened from a connect-only config listens on nothing, and the generated certificates
chain to their CA with the common names the access control names.
"""

from __future__ import annotations

import json
import stat
import time

import pytest

from hardware_bridge.zenoh_config import (
    ENV_VAR,
    ZenohConfigError,
    _decode_addr,
    listening_sockets,
    merged_config,
    open_session,
    resolve_config_file,
    session_report,
)


def _get(mc, key: str):
    return json.loads(mc.config.get_json(key))


def test_without_a_file_our_defaults_apply_and_nothing_listens_unless_asked():
    mc = merged_config(connect=("tcp/127.0.0.1:7447",))
    assert _get(mc, "listen/endpoints") == []  # Zenoh's own default would be tcp/[::]:0
    assert _get(mc, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(mc, "scouting/multicast/enabled") is False
    assert _get(mc, "transport/link/tx/lease") == 1000
    assert mc.mode == "client" and _get(mc, "mode") == "client" and _get(mc, "connect/timeout_ms") == 10000
    assert mc.file is None and mc.from_file == () and mc.ignored == ()
    # a caller's mode (a driving engine: peer), a listener when asked for one
    mc = merged_config(connect=("tcp/127.0.0.1:7447",), mode="peer")
    assert _get(mc, "mode") == "peer" and _get(mc, "listen/endpoints") == []
    mc = merged_config(listen=("tcp/127.0.0.1:7447",))
    assert mc.mode == "peer" and _get(mc, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    # the default endpoint only when nothing names one, on the caller's side
    mc = merged_config(default_endpoint="tcp/127.0.0.1:7447", default_role="listen")
    assert _get(mc, "listen/endpoints") == ["tcp/127.0.0.1:7447"] and _get(mc, "connect/endpoints") == []
    mc = merged_config(connect=("tcp/10.0.0.1:7447",), default_endpoint="tcp/127.0.0.1:7447", default_role="listen")
    assert _get(mc, "listen/endpoints") == [] and _get(mc, "connect/endpoints") == ["tcp/10.0.0.1:7447"]


def test_what_the_file_sets_wins_and_what_it_leaves_out_gets_our_default(tmp_path):
    f = tmp_path / "z.json5"
    # JSON5: comments, unquoted keys, trailing commas. multicast "true" is Zenoh's own default: set all the same
    f.write_text("""{ // the operator's file
        scouting: { multicast: { enabled: true, }, },
        transport: { link: { tx: { lease: 3000 } } },
        connect: { endpoints: ["tcp/192.0.2.1:7447"] },
    }""")
    mc = merged_config(
        connect=("tcp/127.0.0.1:9",), listen=(), config_file=f, mode="peer", default_endpoint="tcp/127.0.0.1:7447"
    )
    assert _get(mc, "scouting/multicast/enabled") is True
    assert _get(mc, "transport/link/tx/lease") == 3000
    assert _get(mc, "connect/endpoints") == ["tcp/192.0.2.1:7447"]  # the flag lost, and says so
    assert mc.ignored == ("--connect tcp/127.0.0.1:9 (the file sets connect/endpoints)",)
    assert _get(mc, "listen/endpoints") == []  # left out: ours; the default endpoint not added (the file names one)
    assert _get(mc, "mode") == "peer"
    assert set(mc.from_file) == {"scouting/multicast/enabled", "transport/link/tx/lease", "connect/endpoints"}
    assert set(mc.defaults) == {"mode", "listen/endpoints"}
    d = mc.describe()
    assert d["config_file"] == str(f) and d["connect"] == ["tcp/192.0.2.1:7447"] and d["listen"] == []
    # the file's mode and listeners win too
    f.write_text('{mode: "client", listen: {endpoints: {peer: ["tcp/127.0.0.1:0"]}}}')
    mc = merged_config(config_file=f, mode="peer", listen=("tcp/127.0.0.1:5",))
    assert mc.mode == "client" and _get(mc, "listen/endpoints") == {"peer": ["tcp/127.0.0.1:0"]}
    assert mc.ignored == ("--listen tcp/127.0.0.1:5 (the file sets listen/endpoints)",)


def test_zenoh_config_is_honoured_and_the_flag_beats_it(tmp_path):
    env_file, flag_file = tmp_path / "env.json5", tmp_path / "flag.json5"
    assert resolve_config_file(None, {}) == (None, None)
    assert resolve_config_file(None, {ENV_VAR: ""}) == (None, None)  # empty: unset
    assert resolve_config_file(None, {ENV_VAR: str(env_file)}) == (env_file, ENV_VAR)
    assert resolve_config_file(str(flag_file), {ENV_VAR: str(env_file)}) == (flag_file, "--zenoh-config")
    env_file.write_text("{transport: {link: {tx: {lease: 2500}}}}")
    path, source = resolve_config_file(None, {ENV_VAR: str(env_file)})
    mc = merged_config(config_file=path, source=source)
    assert _get(mc, "transport/link/tx/lease") == 2500 and mc.describe()["config_source"] == ENV_VAR


def test_bad_files_are_refused_naming_the_file(tmp_path):
    missing = tmp_path / "missing.json5"
    with pytest.raises(ZenohConfigError, match=r"missing\.json5: cannot read it"):
        merged_config(config_file=missing)
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(ZenohConfigError, match=r"bad\.json5: not valid JSON5"):
        merged_config(config_file=bad)
    bad.write_text("{no_such_key: 1}")
    with pytest.raises(ZenohConfigError, match=r"bad\.json5: refused by Zenoh"):
        merged_config(config_file=bad)
    bad.write_text("[1, 2]")
    with pytest.raises(ZenohConfigError, match="top level must be an object"):
        merged_config(config_file=bad)


def test_proc_addresses_decode():
    assert _decode_addr("0100007F:1D17") == ("127.0.0.1", 7447)
    assert _decode_addr("00000000000000000000000001000000:0050") == ("::1", 80)


def test_a_connect_only_session_listens_on_nothing_and_a_listener_reports_its_real_port():
    server = merged_config(listen=("tcp/127.0.0.1:0",))  # an ephemeral port: the report must find it
    s1, bound = open_session(server)
    try:
        assert len(bound) == 1 and bound[0].startswith("tcp/127.0.0.1:") and not bound[0].endswith(":0"), bound
        ep = bound[0]
        before = listening_sockets()
        client = merged_config(connect=(ep,), mode="peer")
        s2, bound2 = open_session(client)
        try:
            assert bound2 == () and listening_sockets() == before  # no socket nobody asked for
            deadline = time.monotonic() + 5
            while not session_report(s2, client, bound2)["links"] and time.monotonic() < deadline:
                time.sleep(0.02)
            rep = session_report(s2, client, bound2)
            assert rep["listening"] == [] and rep["links"][0]["dst"] == ep and rep["zid"] == str(s2.zid())
            assert rep["links"][0]["remote_zid"] == str(s1.zid())
        finally:
            s2.close()
    finally:
        s1.close()


def test_certs_init_writes_a_ca_certificates_and_configs(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    from umm_cli.main import main

    d = tmp_path / "certs"
    assert main(["certs", "init", str(d), "--robot", "r1", "--watchers", "2", "--days", "10"]) == 0
    names = sorted(p.name for p in d.iterdir())
    stems = ["bridge", "ca", "engine", "watcher-1", "watcher-2"]
    assert names == sorted(
        [f"{s}.{e}" for s in stems for e in ("key", "crt")] + [f"{s}.json5" for s in stems if s != "ca"]
    )
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for p in d.glob("*.key"):
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    ca = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    cns = {}
    for s in stems[:1] + stems[2:]:
        cert = x509.load_pem_x509_certificate((d / f"{s}.crt").read_bytes())
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        cns[s] = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert 9 <= (cert.not_valid_after_utc - cert.not_valid_before_utc).days <= 10
    assert cns == {
        "bridge": "umm-r1-bridge",
        "engine": "umm-r1-engine",
        "watcher-1": "umm-r1-watcher-1",
        "watcher-2": "umm-r1-watcher-2",
    }
    # the configs are valid Zenoh configs, mutual TLS, access control by those names
    for s in ("bridge", "engine", "watcher-1"):
        mc = merged_config(config_file=d / f"{s}.json5")
        assert _get(mc, "transport/link/tls/enable_mtls") is True
        acl = _get(mc, "access_control")
        assert acl["enabled"] and acl["default_permission"] == "deny"
        subjects = {x["id"]: x["cert_common_names"] for x in acl["subjects"]}
        assert subjects["watcher"] == ["umm-r1-watcher-1", "umm-r1-watcher-2"]
    bridge = merged_config(config_file=d / "bridge.json5")
    assert bridge.listen == ("tls/127.0.0.1:7447",) and bridge.connect == () and bridge.mode == "peer"
    assert merged_config(config_file=d / "engine.json5").connect == ("tls/127.0.0.1:7447",)
    assert merged_config(config_file=d / "watcher-1.json5").mode == "client"
    # only the engine may put commands into the bridge
    acl = _get(bridge, "access_control")
    puts_in = {r["id"] for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]}
    assert puts_in == {"engine-commands-in"}
    (pol,) = [p for p in acl["policies"] if "engine-commands-in" in p["rules"]]
    assert pol["subjects"] == ["engine"]


def test_certs_init_refuses_an_existing_directory_and_a_bad_robot(tmp_path, capsys):
    from umm_cli.main import main

    d = tmp_path / "c"
    assert main(["certs", "init", str(d), "--robot", "r1"]) == 0
    first = (d / "ca.crt").read_bytes()
    assert main(["certs", "init", str(d), "--robot", "r1"]) == 2
    assert "exists and is not empty" in capsys.readouterr().err and (d / "ca.crt").read_bytes() == first
    assert main(["certs", "init", str(d), "--robot", "r1", "--force"]) == 0
    assert (d / "ca.crt").read_bytes() != first
    assert main(["certs", "init", str(tmp_path / "x"), "--robot", "r/1"]) == 2
    assert "--robot" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert main(["certs", "init", str(tmp_path / "y"), "--robot", "r1", "--endpoint", "tcp/127.0.0.1:7447"]) == 2
    assert "must be tls/HOST:PORT" in capsys.readouterr().err
