"""ADS cycle time of the TwinCAT backend against pyads' test server on loopback (issue 6, TwinCAT backend).

One cycle = `sample()` (the 9 sensor symbols) + `apply()` (3 commands, enable, heartbeat), as the bridge does every
10 ms. The "PLC" is pyads' AdsTestServer + AdvancedHandler in this process on a free 127.0.0.1 port, holding the
default symbol map (hardware_bridge/twincat_symbols.toml) as LREAL/BOOL/UDINT variables. Read modes: "sum" (one
ADS sum-read per cycle, the default) and "per_symbol" (one read per symbol). A Python server on loopback, so these
figures bound the client's own cost; a real CX2040 adds the network and its ADS router. Nothing here asserts.

    .venv/bin/python benchmarks/bench_twincat.py [--cycles 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def machine() -> dict:
    import pyads

    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "pyads": pyads.__version__ if hasattr(pyads, "__version__") else "?",
        "loadavg_1m_at_start": round(os.getloadavg()[0], 2),
    }


def summary(a: list[float]) -> dict[str, float]:
    import numpy as np

    us = np.asarray(a) * 1e6
    return {
        "p50": round(float(np.percentile(us, 50)), 1),
        "p99": round(float(np.percentile(us, 99)), 1),
        "max": round(float(us.max()), 1),
    }


def main() -> int:
    from pyads import constants as C
    from pyads.testserver import AdsTestServer, AdvancedHandler, PLCVariable

    from hardware_bridge.twincat import SymbolMap, TwinCATBackend, TwinCATSettings

    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=2000)
    args = ap.parse_args()
    smap = SymbolMap.load()
    handler = AdvancedHandler()
    for s in (*smap.sensors, *smap.commands):
        handler.add_variable(PLCVariable(s.symbol, 0.0, C.ADST_REAL64, "LREAL"))
    handler.add_variable(PLCVariable(smap.enable, False, C.ADST_BIT, "BOOL"))
    handler.add_variable(PLCVariable(smap.heartbeat, 0, C.ADST_UINT32, "UDINT"))
    server = AdsTestServer(handler=handler, ip_address="127.0.0.1", port=0, logging=False)
    port = server.server.getsockname()[1]
    server.server.listen(5)
    server.start()
    out: dict = {"machine": machine(), "cycles": args.cycles, "symbols": {"read": len(smap.sensors), "write": 5}}
    try:
        for mode in ("sum", "per_symbol"):
            b = TwinCATBackend(TwinCATSettings("127.0.0.1.1.1", 851, ip=f"127.0.0.1:{port}", read_mode=mode), smap)
            try:
                n0 = len(server.request_history)
                t_s, t_a, t_c = [], [], []
                for k in range(args.cycles):
                    t0 = time.perf_counter()
                    b.sample(k, 1)
                    t1 = time.perf_counter()
                    b.apply(0.1, -0.1, 0.01, None)
                    t2 = time.perf_counter()
                    t_s.append(t1 - t0)
                    t_a.append(t2 - t1)
                    t_c.append(t2 - t0)
                calls = (len(server.request_history) - n0) / args.cycles
            finally:
                b.close()
            out[mode] = {
                "ads_calls_per_cycle": calls,
                "cycle_us": summary(t_c),
                "sample_us": summary(t_s),
                "apply_us": summary(t_a),
            }
    finally:
        server.close()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
