"""The robots one `umm serve` drives: a `Service` (engine loop, controller, jobs, runs, alarm) and a `Security`
(the control lease) per robot, one token and one lab for all.

A one-robot service (the embedded simulator, or `--robot r1`) is a fleet of one whose store stays in the data dir;
`--robots r1,r2,r3` gives each robot its own loop thread, its own Zenoh session (a robot's link, loss or alarm is
its own) and its store in DATA_DIR/robots/<robot> (`store.robot_data_dir`), its job and run ids prefixed with the
robot ("r1-job-00001": unique across the fleet, and they say whose they are). `--robots auto` takes the robots
whose bridges are alive at start (their liveliness tokens umm/<robot>/alive/bridge); a bridge started later needs
a restart of the service (or a second service: the command authority keeps each robot to one engine). The robots
share one start-up schedule and one design worker process (changes serialise there; every loop keeps running).

Routes reach a robot only through `member(robot)`: the path's `{robot}` under /api/v1/robots/{robot}/..., or none
for the one-robot paths under /api/v1/..., which a fleet of several refuses (409 naming the robots), so a script
written for one robot never drives the wrong one of many.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from server.designs import Designer
from server.errors import ServiceError
from server.security import Security
from server.service import Service, ServiceConfig, slider_drive
from server.store import robot_data_dir
from umm_engine.model.params import Params, table1

#: The most robots one service takes (each is a 100 Hz loop thread in this process: see benchmarks/bench_fleet.py).
MAX_ROBOTS = 32


@dataclass(frozen=True)
class Member:
    """One robot of the fleet: its service and its lease keeper."""

    robot: str
    service: Service
    security: Security


class Fleet:
    """The fleet's members in the order given; build it, `start()` it, `close()` it."""

    def __init__(self, config: ServiceConfig, token: str, params: Params | None = None) -> None:
        self.config = config
        self.params = params or table1()
        self._token = token
        self.token = Security(token)  #: the token check of the routes that name no robot (the lab, /robots)
        self.members: dict[str, Member] = {}
        self._designer: Designer | None = None
        if config.robots == ("auto",):  # umm serve --robots auto: the bridges alive now
            from server.rigs.open import discover_fleet

            config = replace(config, robots=discover_fleet(config))
            self.config = config
        try:
            if not config.robots:
                self._add(config.robot or "sim", config)
            else:
                self._designer = Designer(self.params, slider_drive(config))
                for robot in config.robots:
                    per = replace(
                        config,
                        robot=robot,
                        robots=(),
                        data_dir=robot_data_dir(config.data_dir, robot),
                        id_prefix=f"{robot}-",
                        api_path=f"/api/v1/robots/{robot}",
                    )
                    self._add(robot, per)
        except BaseException:
            self.close()
            raise

    def _add(self, robot: str, config: ServiceConfig) -> None:
        first = next(iter(self.members.values()), None)  # its start-up schedule serves every robot (same config)
        service = Service(config, self.params, designer=self._designer, schedule=first and first.service.schedule)
        security = Security(self._token)
        service.loop.authorize = security.refusal  # the lease checked again when a change is applied
        self.members[robot] = Member(robot, service, security)

    # ---------------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        for m in self.members.values():
            m.service.start()
        if self._designer is not None:
            next(iter(self.members.values())).service.warm_designer()

    def close(self) -> None:
        for m in self.members.values():
            m.service.close()
        if self._designer is not None:
            self._designer.close()

    # ---------------------------------------------------------------------------------- lookup
    @property
    def robots(self) -> list[str]:
        return list(self.members)

    @property
    def single(self) -> Member | None:
        """The member of a one-robot service (None for a fleet of several)."""
        return next(iter(self.members.values())) if len(self.members) == 1 else None

    def member(self, robot: str | None) -> Member:
        """The robot named by a request's path, or the only one: 404 for an unknown robot, 409 for a fleet's
        one-robot path."""
        if robot is None:
            only = self.single
            if only is None:
                raise ServiceError(
                    409,
                    "robot",
                    f"this service drives {len(self.members)} robots ({', '.join(self.members)}): name one, "
                    "/api/v1/robots/{robot}/... (GET /api/v1/robots lists them)",
                    robots=self.robots,
                )
            return only
        found = self.members.get(robot)
        if found is None:
            raise ServiceError(
                404,
                "robot",
                f"robot {robot!r} is not served here; robots: {', '.join(self.members)}",
                robots=self.robots,
            )
        return found

    def overview(self) -> list[dict[str, object]]:
        """Each robot at a glance (GET /api/v1/robots, the console's fleet table)."""
        return [self.summary(m) for m in self.members.values()]

    @staticmethod
    def summary(m: Member) -> dict[str, object]:
        svc = m.service
        view = svc.loop.job_view
        lease = m.security.current()
        stats = svc.loop.stats
        return {
            "robot": m.robot,
            "backend": svc.rig.name,
            "read_only": svc.config.read_only,
            "controller": svc.loop.controller.get("name"),
            "job": None if view is None else {"id": view.job_id, "move_index": view.move_index, "phase": view.phase},
            "queued_jobs": len(svc.loop.queued_ids()),
            "alarm": svc.loop.alarm,
            "alarm_unacknowledged": svc.loop.unacknowledged,
            "running": svc.loop.running,
            "t": svc.loop.t,
            "ticks": stats.ticks,
            "deadline_misses": stats.misses,
            "lease": None if lease is None else {"holder": lease.holder, "expires_at": lease.expires_at},
        }
