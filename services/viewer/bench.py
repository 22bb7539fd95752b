"""`intap bench` for the viewer: the bridge's cost per robot sample at the live rates (500 Hz wrench and pose,
100 Hz gripper, flushed every 50 ms), logging to an .rrd file, with Rerun's own encoding threads counted."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

from services.viewer import core
from shared import keys
from shared.bench import Result

#: CPU per message (this process, all threads): 1100 messages/s at 50 us is 5.5 % of one core
TARGET_US = 50.0


def bridge_cost(seconds: float = 60.0) -> tuple[float, float, int]:
    """(wall us per message in the bridge, CPU us per message of the whole process, messages) for
    `seconds` of robot data: ft and pose at 500 Hz, gripper at 100 Hz, a flush every 50 ms."""
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        rec = rr.RecordingStream("intap_bench", recording_id="bench")
        rec.save(Path(tmp) / "bench.rrd")
        bridge = core.ViewerBridge(rec, compensate=core.tool_weight_compensation)
        bridge.handle(keys.ROBOT_TOOL, {"name": "gripper", "mass": 0.85, "com": [0.0, 0.0, 0.05], "t": 0.0})
        messages: list[tuple[str, dict]] = []
        for i in range(int(seconds * 500)):
            t = i / 500
            f = rng.normal(size=6).tolist()
            messages.append((keys.ROBOT_FT, {"t": t, "f": f[:3], "tau": f[3:]}))
            messages.append((keys.ROBOT_POSE, {"t": t, "p": [0.4 + 0.1 * np.sin(t), 0.0, 0.3], "q": [1.0, 0, 0, 0]}))
            if i % 5 == 0:
                messages.append((keys.ROBOT_GRIPPER, {"t": t, "width": 1.0, "status": -1}))
        per_flush = len(messages) // int(seconds / 0.05)
        cpu0, wall = time.process_time(), 0.0
        for start in range(0, len(messages), per_flush):
            t0 = time.perf_counter()
            for key, msg in messages[start:start + per_flush]:
                bridge.handle(key, msg)
            bridge.flush()
            wall += time.perf_counter() - t0
        rec.flush()
        cpu = time.process_time() - cpu0
        rec.disconnect()
    n = len(messages)
    return 1e6 * wall / n, 1e6 * cpu / n, n


def _bench() -> Result:
    wall_us, cpu_us, n = bridge_cost()
    return Result("viewer: cost per robot message", cpu_us, "us", f"<= {TARGET_US:g} us", cpu_us <= TARGET_US,
                  f"process CPU incl. Rerun's threads; {wall_us:.1f} us in the bridge itself; {n} messages")


BENCHES = {"viewer_message_cost": _bench}
