"""Commands for recordings: `intap record`, `intap replay` and `intap export`.

`record` writes what a cell publishes to an MCAP file, `replay` publishes a file back onto Zenoh at real
time × speed, `export` converts between MCAP and CSV. (`intap dataset generate`, simulated training sets,
is `lab.dataset`.)
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import zenoh
from tqdm import tqdm

from shared import keys, schema
from shared.cli import CliError
from shared.recording_files import (
    McapRecordingWriter,
    read_mcap_messages,
    read_recording,
    write_recording,
)
from shared.ros_mapping import add_topic_args, topics_from_args
from shared.rosbag import RosbagError, write_rosbag2
from shared.service import MSGPACK, stop_signals
from shared.session import add_zenoh_args, open_session, settings_from_args

log = logging.getLogger(__name__)

#: recorder: seconds between chunk flushes (what a crash can lose at most), and its queue bound
FLUSH_PERIOD_S = 1.0
RECORD_QUEUE = 200_000
#: after teach/state recording=false, keep recording this long for the last messages (e.g. sim/truth)
LINGER_S = 0.5
EXPORT_FORMATS = ("mcap", "csv", "rosbag2")


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record what the cell publishes to an MCAP file")
    p.add_argument("--out", required=True, type=Path, help="the .mcap file to write")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: at Ctrl-C, or when teaching ends: "
                   "teach/state recording true, then false)")
    add_zenoh_args(p)
    p.set_defaults(func=_record)

    p = sub.add_parser("replay", help="publish a recording back onto Zenoh")
    p.add_argument("file", type=Path, help="the .mcap or .csv recording")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time factor: 1 real time, 2 twice as fast, 0 as fast as possible (default 1)")
    add_zenoh_args(p)
    p.set_defaults(func=_replay)

    p = sub.add_parser("export", help="convert a recording (MCAP, CSV + labels CSV, rosbag2)")
    p.add_argument("file", type=Path, help="the .mcap or .csv recording, or a ROS 2 bag (rosbag2 folder, .db3)")
    p.add_argument("--out", required=True, type=Path,
                   help="the .csv or .mcap file, or the rosbag2 folder, to write (a CSV's truth goes to "
                   "<stem>.labels.csv)")
    p.add_argument("--to", choices=EXPORT_FORMATS,
                   help="the format to write (default: from --out: .csv, .mcap, else rosbag2). rosbag2: a folder of "
                   "mcap storage with WrenchStamped, PoseStamped, the gripper's JointState and the skills on "
                   "/intap/skills (std_msgs/String JSON), for ros2 bag info / play")
    add_topic_args(p)
    p.set_defaults(func=_export)




# -------------------------------------------------------------------------------------------- record


def _record(args: argparse.Namespace) -> int:
    out: Path = args.out
    if out.suffix.lower() != ".mcap":
        raise CliError(f"record: --out must be an .mcap file, got {out}")
    if not out.parent.is_dir():
        raise CliError(f"record: folder {out.parent} does not exist")
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"record: --duration must be positive, got {args.duration:g}")
    settings = settings_from_args(args)
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(RECORD_QUEUE)
    dropped = [0]

    def listener(key: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh's thread: no blocking, no Zenoh calls
            try:
                inbox.put_nowait((key, sample.payload.to_bytes()))
            except queue.Full:
                dropped[0] += 1
        return on_sample

    stop = threading.Event()
    meta: dict[str, Any] = {"source": "intap record", "namespace": settings.namespace,
                            "started": datetime.now(UTC).isoformat(timespec="seconds")}
    rejected = 0
    teaching_seen = teaching_ended = False
    last_t = 0.0
    with stop_signals(stop), open_session(settings) as session, McapRecordingWriter(out, meta) as writer:
        subs = [session.declare_subscriber(k, listener(k)) for k in keys.RECORDED_KEYS]
        until = f"for {args.duration:g} s" if args.duration else "until Ctrl-C or the end of teaching"
        print(f"intap: recording {', '.join(keys.RECORDED_KEYS)} to {out} {until}", flush=True)
        end = time.monotonic() + args.duration if args.duration else float("inf")
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        try:
            while not stop.is_set() and time.monotonic() < end:
                try:
                    key, data = inbox.get(timeout=0.1)
                except queue.Empty:
                    key = ""
                if key:
                    try:
                        msg = schema.decode(key, data)
                    except schema.SchemaError as e:
                        rejected += 1
                        if rejected <= 10:
                            log.warning("rejected a payload on %s: %s", key, e)
                        continue
                    last_t = float(msg.get("t", last_t))
                    writer.write(key, msg, last_t)  # validated: written as the file's JSON
                    if key == keys.TEACH_STATE:  # the end of teaching ends the recording
                        if msg["recording"]:
                            teaching_seen = True
                            meta["demo_id"] = msg["demo_id"]
                        elif teaching_seen and not teaching_ended:
                            teaching_ended = True
                            end = min(end, time.monotonic() + LINGER_S)
                if time.monotonic() >= next_flush:
                    writer.flush()
                    next_flush = time.monotonic() + FLUSH_PERIOD_S
        except KeyboardInterrupt:
            stop.set()
        finally:
            for s in subs:
                s.undeclare()
            reason = "interrupted" if stop.is_set() else "teaching stopped" if teaching_ended else "duration"
            writer.write_meta({**meta, "stopped": reason, "messages": writer.count,
                               "rejected_live": rejected, "dropped_live": dropped[0]})
    print(f"intap: {reason}; wrote {writer.count} messages to {out}"
          + (f" ({rejected} invalid rejected)" if rejected else "")
          + (f" ({dropped[0]} dropped: recorder too slow)" if dropped[0] else ""))
    return 0


# -------------------------------------------------------------------------------------------- replay


def _replay_messages(path: Path) -> list[tuple[str, float, dict[str, Any]]]:
    if path.suffix.lower() == ".mcap":
        return read_mcap_messages(path).messages
    rec = read_recording(path)
    return list(rec.messages())


def _replay(args: argparse.Namespace) -> int:
    if not args.speed >= 0:
        raise CliError(f"replay: --speed must be 0 (as fast as possible) or positive, got {args.speed:g}")
    messages = _replay_messages(args.file)
    if not messages:
        raise CliError(f"replay: {args.file} holds no messages")
    stop = threading.Event()
    t_first = messages[0][1]
    published = 0
    with stop_signals(stop), open_session(args) as session:
        publishers: dict[str, zenoh.Publisher] = {}
        start = time.monotonic()
        try:
            for key, t, msg in tqdm(messages, desc=f"replay {args.file.name}", unit="msg"):
                due = start + (t - t_first) / args.speed if args.speed > 0 else 0.0
                if stop.wait(max(0.0, due - time.monotonic())):  # set by Ctrl-C / SIGTERM
                    break
                pub = publishers.get(key)
                if pub is None:
                    pub = session.declare_publisher(key, encoding=MSGPACK,
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
                    publishers[key] = pub
                pub.put(schema.encode(key, msg))
                published += 1
        except KeyboardInterrupt:
            stop.set()
        finally:
            for pub in publishers.values():
                pub.undeclare()
    done = "stopped after" if stop.is_set() else "replayed"
    print(f"intap: {done} {published} of {len(messages)} messages "
          f"({messages[-1][1] - t_first:.1f} s of recording) in {time.monotonic() - start:.1f} s")
    return 0


# -------------------------------------------------------------------------------------------- export


def _export(args: argparse.Namespace) -> int:
    if args.out.resolve() == args.file.resolve():
        raise CliError("export: --out must differ from the input file")
    suffix = args.out.suffix.lower()
    to = args.to or {".csv": "csv", ".mcap": "mcap"}.get(suffix, "rosbag2")
    if to != "rosbag2" and suffix != f".{to}":
        raise CliError(f"export: --to {to} writes a .{to} file; --out is {args.out}")
    if to == "rosbag2" and args.out.exists():
        raise CliError(f"export: {args.out} exists already; a rosbag2 is written as a new folder")
    rec = read_recording(args.file, topics_from_args(args))
    if to == "rosbag2":
        try:
            write_rosbag2(rec, args.out)
        except RosbagError as e:
            raise CliError(f"export: {e}") from None
    else:
        write_recording(rec, args.out)
    extra = " (+ labels)" if rec.truth and to == "csv" else f" ({len(rec.truth)} skills)" if rec.truth else ""
    print(f"intap: wrote {args.out}{extra}: {len(rec.ft_t)} force/torque samples, {rec.duration:.1f} s")
    return 0
