"""Open the rig `umm serve` was configured for: the embedded simulator, or the robot over Zenoh (its errors
as the service's refusals, its session summarised on stderr)."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

import numpy as np

from server.errors import ServiceError
from server.rigs import Rig
from server.rigs.sim import SimRig
from umm_engine.model.dynamics import Model

if TYPE_CHECKING:
    from server.service import ServiceConfig


#: `--robots auto`: how long the start-up waits for the bridges' liveliness tokens, s.
DISCOVER_S = 2.0


def discover_fleet(config: ServiceConfig) -> tuple[str, ...]:
    """`umm serve --robots auto`: the robots whose bridge token umm/<robot>/alive/bridge is live now, found with
    the service's own Zenoh config (its endpoints, file and certificates); 503 naming where it looked if none."""
    from hardware_bridge.discovery import discover_robots
    from hardware_bridge.zenoh_config import ZenohConfigError, merged_config, open_session

    try:
        merged = merged_config(
            config.connect,
            (),
            config_file=config.zenoh_config,
            source=config.zenoh_config_source,
            mode="client",
            default_endpoint=config.zenoh_default_endpoint,
        )
        session, _ = open_session(merged)
    except ZenohConfigError as exc:
        raise ServiceError(422, "zenoh_config", str(exc)) from None
    except Exception as exc:
        raise ServiceError(503, "zenoh", f"the Zenoh session did not open: {exc}") from None
    try:
        robots = discover_robots(session, DISCOVER_S)
    finally:
        session.close()
    if not robots:
        raise ServiceError(
            503,
            "robots",
            f"robots = auto: no bridge token under umm/*/alive/bridge within {DISCOVER_S:g} s "
            f"(connecting to {list(config.connect) or config.zenoh_default_endpoint}); start the bridges first",
        )
    return tuple(robots)


def open_rig(config: ServiceConfig, model: Model, x0: np.ndarray, policy: str) -> Rig:
    """The rig of `config.backend`, started at `x0` (the simulator) or connected (Zenoh, the schedule's policy)."""
    if config.backend != "zenoh":
        return SimRig(model, x0, noise_scale=config.noise_scale, slider=config.slider)
    from hardware_bridge.engine_link import ZenohRig, ZenohRigConfig
    from hardware_bridge.zenoh_config import ZenohConfigError

    try:
        rig = ZenohRig(
            model,
            ZenohRigConfig(
                config.robot,
                config.connect,
                config.listen,
                read_only=config.read_only,
                zenoh_config=config.zenoh_config,
                zenoh_config_source=config.zenoh_config_source,
                default_endpoint=config.zenoh_default_endpoint,
            ),
            Ts=config.Ts,
            policy=policy,
        )
    except ZenohConfigError as exc:
        raise ServiceError(422, "zenoh_config", str(exc)) from None
    except ValueError as exc:
        raise ServiceError(422, "robot", str(exc)) from None
    except Exception as exc:  # zenoh.ZError: a listen endpoint taken, a watcher's bridge not reachable
        raise ServiceError(503, "zenoh", f"the Zenoh session did not open: {exc}") from None
    z = rig.bridge_status()["zenoh"]
    for note in z["ignored_flags"]:
        print(f"umm serve: warning: ignored {note}", file=sys.stderr, flush=True)
    print(
        f"umm serve: Zenoh {z['mode']} {z['zid']}, config {z['config_file'] or 'built in'}, listening on "
        f"{z['listening']}, connecting to {z['connect']}",
        file=sys.stderr,
        flush=True,
    )
    return rig
