"""The router's config (hardware_bridge/router.py, router_tls.py), discovery's parsing (discovery.py) and the
configs PROTOCOL.md's Topologies show (hardware_bridge/topologies/): in-process, no router runs here.

Endpoints are refused naming the flag and the value; the router's defaults go only where the user's file is
silent; `--tls` needs the router's certificate; every JSON5 block of the Topologies section is a shipped file (or,
for the home watcher, what `--issue-cert` writes) and Zenoh and `umm router` accept it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import json5
import pytest

from hardware_bridge import certs as C
from hardware_bridge.discovery import discover_robots, robot_of_token, summarize_status
from hardware_bridge.router import DEFAULT_LISTEN, RouterError, check_endpoint, router_config, router_merged
from hardware_bridge.router_tls import issue_router_certificate, router_access_control, router_cn
from hardware_bridge.zenoh_config import ZenohConfigError, merged_config

HB = Path(__file__).resolve().parents[2] / "hardware_bridge"
TOPOLOGIES = HB / "topologies"


def _get(cfg, key: str):
    return json.loads(cfg.get_json(key))


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/router-a.example:7447", "udp/h:1"])
def test_good_endpoints_pass(ep):
    assert check_endpoint("--connect", ep) == ep


@pytest.mark.parametrize(
    ("flag", "ep", "why"),
    [
        ("--listen", "nonsense", "not an endpoint"),
        ("--listen", "foo/1.2.3.4:1", "not an endpoint"),
        ("--listen", "tcp/127.0.0.1", "HOST:PORT"),
        ("--connect", "tcp/127.0.0.1:0", "port 1-65535"),
        ("--listen", "tcp/127.0.0.1:70000", "port 0-65535"),
        ("--connect", "tcp/", "not an endpoint"),
    ],
)
def test_bad_endpoints_are_refused_naming_flag_and_value(flag, ep, why):
    with pytest.raises(RouterError) as exc:
        check_endpoint(flag, ep)
    assert str(exc.value).startswith(f"{flag} {ep!r}") and why in str(exc.value), exc.value


def test_the_router_defaults_loopback_no_scouting_and_a_1_s_lease():
    m = router_merged()
    assert m.mode == "router" and m.listen == (DEFAULT_LISTEN,) and m.connect == ()
    assert _get(m.config, "mode") == "router"
    assert _get(m.config, "listen/endpoints") == [DEFAULT_LISTEN]
    assert _get(m.config, "scouting/multicast/enabled") is False and _get(m.config, "scouting/gossip/enabled") is False
    assert _get(m.config, "transport/link/tx/lease") == 1000
    assert {"scouting/gossip/enabled", "scouting/multicast/enabled", "listen/endpoints"} <= set(m.defaults)
    cfg = router_config(("tcp/127.0.0.1:7500",), ("tcp/127.0.0.1:7501",))
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7500"]
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7501"]


def test_what_the_file_sets_wins_and_an_overridden_flag_is_reported(tmp_path):
    f = tmp_path / "r.json5"
    f.write_text('{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:7600"]}, scouting: {gossip: {enabled: true}}}')
    m = router_merged(listen=("tcp/127.0.0.1:7601",), zenoh_config=f)
    assert m.listen == ("tcp/127.0.0.1:7600",) and _get(m.config, "scouting/gossip/enabled") is True
    assert "scouting/gossip/enabled" in m.from_file and "scouting/gossip/enabled" not in m.defaults
    assert m.ignored and m.ignored[0].startswith("--listen tcp/127.0.0.1:7601"), m.ignored
    assert _get(m.config, "scouting/multicast/enabled") is False  # the file is silent there: ours


def test_a_file_of_another_mode_or_a_bad_file_is_refused(tmp_path):
    peer = tmp_path / "peer.json5"
    peer.write_text('{mode: "peer"}')
    with pytest.raises(ZenohConfigError, match="mode 'peer'"):
        router_merged(zenoh_config=peer)
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(ZenohConfigError, match="not valid JSON5"):
        router_merged(zenoh_config=bad)
    with pytest.raises(RouterError, match="lease_ms"):
        router_merged(lease_ms=10)


def test_tls_needs_the_routers_certificate_then_speaks_mutual_tls_with_access_control(tmp_path):
    d = tmp_path / "certs"
    C.init_certs(d, "r7", watchers=2)
    with pytest.raises(RouterError, match=r"--tls .*router\.crt"):
        router_merged(tls_dir=d)
    with pytest.raises(RouterError, match="tls/HOST:PORT"):
        issue_router_certificate(d, "tcp/127.0.0.1:7447")
    written = issue_router_certificate(d, "tls/0.0.0.0:7447", ("site.example.org",))
    names = {p.name for p in written}
    assert {
        "router.key",
        "router.crt",
        "router.json5",
        "engine-via-router.json5",
        "watcher-2-via-router.json5",
    } <= names
    assert (d / "router.key").stat().st_mode & 0o777 == 0o600
    m = router_merged(tls_dir=d)
    assert m.listen == ("tls/127.0.0.1:7447",)
    assert _get(m.config, "transport/link/tls/enable_mtls") is True
    assert _get(m.config, "transport/link/tls/listen_certificate") == str((d / "router.crt").resolve())
    acl = _get(m.config, "access_control")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    # the router's certificate chains to the CA, names the router and the --host
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((d / "router.crt").read_bytes())
    ca = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    cert.verify_directly_issued_by(ca)
    cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(x509.DNSName)
    assert cn == router_cn("r7") == "umm-r7-router" and "site.example.org" in sans
    # router.json5 is the same config as --tls (what zenohd -c reads)
    whole = router_merged(zenoh_config=d / "router.json5")
    assert _get(whole.config, "access_control") == acl and whole.listen == ("tls/0.0.0.0:7447",)
    # the via-router configs connect to the router (0.0.0.0 -> loopback) and accept what it relays
    eng = json5.loads((d / "engine-via-router.json5").read_text())
    assert eng["connect"]["endpoints"] == ["tls/127.0.0.1:7447"] and eng["listen"]["endpoints"] == []
    assert {s["id"]: s["cert_common_names"] for s in eng["access_control"]["subjects"]}["bridge"] == ["umm-r7-router"]


def test_the_routers_access_control_names_each_identity_once_and_every_rule_exists():
    acl = router_access_control("r1", watchers=2)
    ids = {r["id"] for r in acl["rules"]}
    assert all(set(p["rules"]) <= ids for p in acl["policies"]), acl["policies"]
    cns = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert cns == {
        "bridge": ["umm-r1-bridge"],
        "engine": ["umm-r1-engine"],
        "watcher": ["umm-r1-watcher-1", "umm-r1-watcher-2"],
    }
    by = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}
    assert "engine-commands-in" in by["engine"] and "engine-commands-in" not in by["watcher"]
    assert "bridge-data-in" in by["bridge"] and "bridge-data-in" not in by["engine"] | by["watcher"]


def test_robot_ids_come_from_bridge_tokens_only():
    assert robot_of_token("umm/r1/alive/bridge") == "r1"
    assert robot_of_token("umm/r-2_b/alive/bridge") == "r-2_b"
    for key in ("umm/r1/alive/engine/0badf00d", "umm/r1/alive", "x/r1/alive/bridge", "umm/r 1/alive/bridge"):
        assert robot_of_token(key) is None, key
    with pytest.raises(ValueError, match="timeout_s"):
        discover_robots(None, 0.0)
    s = summarize_status({"backend": "emulator", "epoch": 48879, "safe_state": True, "authority": {"bound": None}})
    assert s["epoch"] == "0000beef" and s["commander"] is None and s["safe_state"] is True


# ------------------------------------------------------------------------------------------------ the docs' configs
def _topology_blocks() -> list[str]:
    text = (HB / "PROTOCOL.md").read_text()
    section = text[text.index("## Topologies") :]
    section = section[: section.index("\n## ", 1)]
    return re.findall(r"```json5\n(.*?)```", section, flags=re.S)


def test_every_shipped_topology_config_is_accepted():
    files = sorted(TOPOLOGIES.glob("*.json5"))
    assert {f.name for f in files} == {"site-a-router.json5", "site-b-router.json5", "engine-client.json5"}
    for f in files:
        doc = json5.loads(f.read_text())
        if doc["mode"] == "router":
            m = router_merged(zenoh_config=f)
            assert m.listen == ("tcp/0.0.0.0:7447",) and "listen/endpoints" in m.from_file, f
            assert _get(m.config, "scouting/gossip/enabled") is False
        else:
            m = merged_config(config_file=f)
            assert m.mode == "client" and m.listen == () and m.connect == tuple(doc["connect"]["endpoints"])
    b = json5.loads((TOPOLOGIES / "site-b-router.json5").read_text())
    assert b["connect"]["endpoints"] == ["tcp/router-a.site-a.example:7447"]


def test_every_config_in_the_topologies_section_is_a_shipped_or_generated_one(tmp_path):
    blocks = _topology_blocks()
    assert len(blocks) == 4, len(blocks)
    shipped = {f.name: json5.loads(f.read_text()) for f in TOPOLOGIES.glob("*.json5")}
    d = tmp_path / "certs"
    C.init_certs(d, "r1")
    issue_router_certificate(d, "tls/0.0.0.0:7447")
    generated = json5.loads((d / "watcher-via-router.json5").read_text())
    del generated["access_control"]
    matched = []
    for block in blocks:
        import zenoh

        zenoh.Config.from_json5(block)  # Zenoh accepts it as it stands
        doc = json5.loads(block)
        same = [n for n, s in shipped.items() if s == doc]
        if same:
            matched += same
            assert block.strip() == (TOPOLOGIES / same[0]).read_text().strip(), same  # shown verbatim
            continue
        # the home watcher: what --issue-cert writes, with the router's public name and the certificates' paths
        tls = generated["transport"]["link"]["tls"]
        for k in ("root_ca_certificate", "connect_private_key", "connect_certificate"):
            tls[k] = doc["transport"]["link"]["tls"][k]
            assert Path(tls[k]).name == {"root_ca_certificate": "ca.crt"}.get(k, "watcher" + Path(tls[k]).suffix)
        generated["connect"]["endpoints"] = ["tls/site-a.example.org:7447"]
        assert doc == generated, (doc, generated)
        matched.append("watcher-via-router")
    assert sorted(matched) == [
        "engine-client.json5",
        "site-a-router.json5",
        "site-b-router.json5",
        "watcher-via-router",
    ]
