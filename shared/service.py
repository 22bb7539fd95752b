"""The service base every InTAP process stands on, and the client side of its queries.

A `Service` opens one Zenoh session, declares its liveliness token `service/<name>` and a
`service/<name>/health` queryable, and runs one worker thread: Zenoh callbacks only put the raw sample or
query on a bounded queue, and the worker decodes, validates and calls the handlers. The queue holds about
40 s of the robot streams (3 x 500 Hz), so a worker that lags on a loaded machine catches up instead of
losing samples; only a worker stalled for longer drops (counted as `dropped.queue_full`, logged with the
backlog once a second; the health's `queue_max` is the longest backlog seen). So handlers never run on
Zenoh's threads, need no locks, and bad input is counted, logged and dropped in one place. SIGINT/SIGTERM
stop the loop; the session is always closed.

CPU on a shared machine: while it serves in its own process (its main thread), a service's native thread pools
(OpenBLAS, OpenMP) are limited to `native_threads` (1): their idle workers spin, and on a few cores shared by many
processes that spinning costs every service latency (the ten-cell figures: docs/performance.md, "Load").
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import re
import secrets
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import zenoh
from threadpoolctl import threadpool_limits

from shared import clock, keys, schema
from shared.session import SessionSettings, open_session, settings_from_args

log = logging.getLogger(__name__)

MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding("application/json")
#: the selector parameter that asks for a JSON reply (`graph/current?format=json`), for generic Zenoh tools that
#: print `reply.ok.payload.to_string()`; its values
FORMAT_PARAMETER = "format"
REPLY_FORMATS = ("msgpack", "json")
#: how long a service may miss a service it needs before it refuses to act (ARCHITECTURE.md section 9)
PRESENCE_GRACE_S = 3.0


class QueryError(Exception):
    """Raised by a query handler: becomes the error reply `{error: code, message}`."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class RemoteError(Exception):
    """A query answered with an error reply, no reply, or a timeout (client side)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{message} [{code}]")
        self.code = code
        self.message = message


def reply_payload(msg: Mapping[str, Any], as_json: bool = False) -> tuple[bytes, zenoh.Encoding]:
    """A reply's payload and encoding: a msgpack map, or (`format=json`) its JSON text."""
    return (schema.to_json(msg), JSON) if as_json else (schema.pack(msg), MSGPACK)


def wants_json(query: zenoh.Query) -> bool:
    """Whether a query asks for a JSON reply: its selector has `format=json` (separated from the other
    parameters by `;` or `&`), or a `format` this service does not know (whose refusal a person then reads).
    Read before the arguments are checked, so that a refusal is JSON too."""
    params = query.parameters
    if not params:
        return False
    text = str(params)
    if len(text) > schema.SELECTOR_BYTES:
        return False
    return dict(selector_pairs(text)).get(FORMAT_PARAMETER, "msgpack") != "msgpack"


class JsonMirror:
    """The JSON text of what one publisher sends, put on `json/<key>` only while something subscribes to it.

    The wire format of the key space stays msgpack (ARCHITECTURE.md section 3); the mirror is for tools that
    print `sample.payload.to_string()` (zenoh-python's `z_sub.py -k 'intap/cell0/json/robot/ft'`). A matching
    listener keeps `matching` current, so with no subscriber a publication costs one attribute test."""

    def __init__(self, session: zenoh.Session, key: str,
                 congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.DROP) -> None:
        self.publisher = session.declare_publisher(keys.json_mirror(key), encoding=JSON,
                                                   congestion_control=congestion_control)
        self.matching = False
        self._listener = self.publisher.declare_matching_listener(self._on_status)
        self.matching = self.publisher.matching_status.matching  # after the listener: no change is missed

    def _on_status(self, status: zenoh.MatchingStatus) -> None:  # Zenoh's thread: one assignment
        self.matching = status.matching

    def put(self, msg: Mapping[str, Any]) -> None:
        """Publish `msg` (already validated) as JSON if anything subscribes to the mirror."""
        if self.matching:
            self.publisher.put(schema.to_json(msg))

    def undeclare(self) -> None:
        self._listener.undeclare()
        self.publisher.undeclare()


class Responder:
    """A query answered later (by a deferred queryable): call `reply(map)` or `fail(code, message)` once."""

    def __init__(self, query: zenoh.Query, counters: Counter[str], key: str, reply_key: str,
                 as_json: bool = False) -> None:
        self._query: zenoh.Query | None = query
        self._counters = counters
        self._key = key
        self._reply_key = reply_key
        self._as_json = as_json

    @property
    def pending(self) -> bool:
        return self._query is not None

    def reply(self, msg: dict[str, Any]) -> None:
        if self._query is not None:
            payload, encoding = reply_payload(msg, self._as_json)
            self._query.reply(self._reply_key, payload, encoding=encoding)
            self._counters[f"queries.{self._key}"] += 1
            self._close()

    def fail(self, code: str, message: str) -> None:
        if self._query is not None:
            payload, encoding = reply_payload({"error": code, "message": message}, self._as_json)
            self._query.reply_err(payload, encoding=encoding)
            self._counters[f"query_errors.{self._key}"] += 1
            self._close()

    def _close(self) -> None:
        query, self._query = self._query, None
        query.drop()


class _WorkQueue:
    """The worker's bounded FIFO (the `queue.Queue` calls the base uses): putting is a deque append that signals
    only a worker that sleeps.

    `queue.Queue` takes a lock and notifies on every put, so each of the ~850 samples a second a segmenter gets
    woke its worker on its own; here the samples that arrive while the worker is busy cost no lock and no wake-up.
    Any thread may put; one thread takes.
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._items: deque[Any] = deque()
        self._wake = threading.Event()

    def put_nowait(self, item: Any) -> None:
        if len(self._items) >= self.maxsize:
            raise queue.Full
        self._items.append(item)
        if not self._wake.is_set():
            self._wake.set()

    def get_nowait(self) -> Any:
        try:
            return self._items.popleft()
        except IndexError:
            raise queue.Empty from None

    def get(self, timeout: float) -> Any:
        """The next item, waiting up to `timeout` seconds for one; queue.Empty if none came."""
        try:
            return self._items.popleft()
        except IndexError:
            pass
        self._wake.clear()
        try:  # an item put before the clear found the flag set and did not set it: look once more
            return self._items.popleft()
        except IndexError:
            pass
        self._wake.wait(timeout)
        return self.get_nowait()

    def qsize(self) -> int:
        return len(self._items)

    def empty(self) -> bool:
        return not self._items

    def full(self) -> bool:
        return len(self._items) >= self.maxsize


@dataclass
class _Sub:
    key: str
    handler: Callable[[dict[str, Any]], None]
    decode: bool  # validate with the key's schema (else: unpack only)
    time_checked: bool


@dataclass
class _Queryable:
    key: str  # the key expression it is declared on (relative; may hold a "*" chunk)
    handler: Callable[..., Any]
    deferred: bool
    acts: bool  # answers only a query on a concrete key of its own
    args: schema.Schema | Mapping[str, schema.Schema]  # its arguments (per op: by the key's last chunk)


class Service:
    """Base of a service: subclass, declare subscriptions and queryables in `setup()`, run with `run()`."""

    name = "service"
    #: items queued for the worker: about 40 s of robot/ft + robot/pose + robot/gripper at 500 Hz each (an item
    #: is about 0.2 kB: some 12 MB when full); 10 000 overflowed under load (a 3 s gap in a demonstration)
    queue_size = 60_000
    tick_period: float | None = None  # seconds between `on_tick()` calls, None for no ticks
    #: threads of native pools (BLAS, OpenMP) while serving: small matrices gain nothing from more, and their
    #: idle workers spin on a machine shared with other services
    native_threads: int | None = 1

    def __init__(self, settings: SessionSettings | None = None) -> None:
        self.settings = (settings or SessionSettings.from_env()).resolved()
        self.counters: Counter[str] = Counter()
        self.log = logging.getLogger(f"intap.{self.name}")
        self.session: zenoh.Session | None = None
        #: the session of the acting queryables: without Zenoh's namespace, which hides a wildcard in the
        #: namespace's part of a query's key (`intap/*/executor/run` arrives as `executor/run`)
        self._keys_session: zenoh.Session | None = None
        self._queue = _WorkQueue(self.queue_size)
        self._queue_max = 0
        self._dropped_logged = (0, 0.0)  # (drops reported, monotonic time of the report)
        self._subs: dict[str, _Sub] = {}
        self._queryables: dict[str, _Queryable] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._mirrors: dict[str, JsonMirror] = {}
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._ready = threading.Event()
        #: judges the times of `time_checked` samples; the items are (subscription, message)
        self._clock: clock.SampleClock[tuple[_Sub, dict[str, Any]]] = clock.SampleClock()
        self._alive: dict[str, bool] = {}
        self._missing_since: dict[str, float] = {}
        self._token_handlers: dict[str, Callable[[str, bool], None]] = {}
        self.started = time.time()

    # ---- to override -------------------------------------------------------------------------
    def setup(self) -> None:
        """Declare subscriptions, queryables and publishers; the session is open."""

    def teardown(self) -> None:
        """Release what `setup()` took; runs on the worker thread before the session closes."""

    def on_tick(self) -> None:
        """Called every `tick_period` seconds on the worker thread."""

    def health_details(self) -> dict[str, Any]:
        """Service-specific fields of the health reply."""
        return {}

    def on_clock_restart(self) -> None:
        """The robot's clock restarted (`shared.clock`): drop what belongs to the old time line. Runs on the
        worker thread, before the first sample of the new line is delivered."""

    # ---- declarations (call from setup) ------------------------------------------------------
    def subscribe(self, key: str, handler: Callable[[dict[str, Any]], None], *, validate: bool = True,
                  time_checked: bool = False, remote_only: bool = False) -> None:
        """Deliver each valid payload on `key` (wildcards allowed) to `handler(msg)` on the worker thread.

        With `time_checked`, samples are judged by their time `t` (`shared.clock`): delivered in time order per
        key, an outlier (back in time, or far ahead) rejected and counted (`rejected.<key>.time_behind|ahead`),
        a restart of the robot's clock announced to `on_clock_restart()` (counted as `clock_restarts`) before
        the new line's samples. With `remote_only`, this service's own publications are not delivered.
        """
        self._subs[key] = _Sub(key, handler, validate, time_checked)
        put = self._enqueue
        self._declared.append(self.session.declare_subscriber(
            key, lambda s, k=key: put(("sample", k, (str(s.key_expr), s.payload.to_bytes()))),
            allowed_origin=zenoh.Locality.REMOTE if remote_only else None))

    def subscribed_keys(self) -> list[str]:
        """The key expressions this service subscribes to (validated ones first)."""
        return sorted(self._subs, key=lambda k: (not self._subs[k].decode, k))

    def queried_keys(self) -> list[str]:
        """The key expressions this service answers queries on (its health queryable included)."""
        return sorted(self._queryables)

    def queryable(self, key: str, handler: Callable[..., Any], *, deferred: bool = False, acts: bool = False,
                  args: schema.Schema | Mapping[str, schema.Schema] | None = None) -> None:
        """Answer queries on `key` with `handler(args, key) -> reply map`; raise QueryError for an error reply.

        `args` is the msgpack map of the query's payload merged with its selector parameters (the payload's
        field wins; a parameter's text becomes a number for a number field), checked against the key's argument
        schema (`schema.QUERY_ARGS`, unless given here) before the handler runs: a payload longer than the
        schema's `max_bytes` is refused before any of it is read (`too_large`), unknown fields and bad values
        with `bad_request`. A queryable that `acts` (moves the robot, starts a motion, changes the stored graph)
        answers only a query on a concrete key of its own: a query with a wildcard (`*`, `**`, `$*`) that
        reaches it is refused (`wildcard`, naming the key to query instead). Refusals count in `refused.<code>`
        and `query_errors.<key>`. Replies go out on the queryable's own concrete key. A `deferred` handler is
        called as `handler(args, key, responder)` and answers later through the `Responder` (raising
        QueryError still answers at once).
        """
        self._queryables[key] = _Queryable(key, handler, deferred, acts, schema.query_args(key) if args is None
                                           else args)
        put = self._enqueue
        session = self._full_keys_session() if acts else self.session
        self._declared.append(session.declare_queryable(self._full_key(key) if acts else key,
                                                        lambda q, k=key: put(("query", k, q))))

    def _full_keys_session(self) -> zenoh.Session:
        """A session of this service's identity without the namespace (the same session if there is none)."""
        if not self.settings.namespace:
            return self.session
        if self._keys_session is None:
            self._keys_session = open_session(replace(self.settings, namespace=""))
        return self._keys_session

    def watch_services(self, names: Iterable[str]) -> None:
        """Track the liveliness of services this one needs (see `missing()`)."""
        for n in names:
            self._alive[n] = False
            self._missing_since[n] = time.monotonic()
        put = self._enqueue
        self._declared.append(self.session.liveliness().declare_subscriber(
            f"{keys.SERVICE}/*", lambda s: put(("alive", str(s.key_expr), s.kind)), history=True))

    def watch_tokens(self, key: str, handler: Callable[[str, bool], None]) -> None:
        """Deliver each liveliness change under `key` (wildcards allowed; the tokens present now first) to
        `handler(token_key, alive)` on the worker thread, in order with the samples and queries."""
        self._token_handlers[key] = handler
        put = self._enqueue
        self._declared.append(self.session.liveliness().declare_subscriber(
            key, lambda s, k=key: put(("token", k, (str(s.key_expr), s.kind))), history=True))

    def publish(self, key: str, msg: dict[str, Any], *, drop: bool = False, check: bool = True) -> None:
        """Validate and publish `msg` on `key`; sensor-like streams pass `drop=True` (never stall)."""
        pub = self._publishers.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
            pub = self.session.declare_publisher(key, congestion_control=cc, encoding=MSGPACK)
            self._publishers[key] = pub
            if not key.startswith(keys.JSON_MIRROR + "/"):
                self._mirrors[key] = mirror = JsonMirror(self.session, key)  # never blocks the service
                self._declared.append(mirror)
        pub.put(schema.encode(key, msg) if check else schema.pack(msg))
        self.counters[f"published.{key}"] += 1
        mirror = self._mirrors.get(key)
        if mirror is not None and mirror.matching:
            try:
                mirror.put(msg)
            except (schema.SchemaError, TypeError) as e:  # a payload JSON cannot hold: the msgpack one went out
                self._rejected(f"json_mirror_errors.{key}", f"no JSON mirror of a payload on {key}: {e}")

    def missing(self) -> list[str]:
        """Watched services absent for longer than the grace period."""
        now = time.monotonic()
        return [n for n, up in self._alive.items()
                if not up and now - self._missing_since[n] > PRESENCE_GRACE_S]

    def is_alive(self, name: str) -> bool:
        return self._alive.get(name, False)

    # ---- running ---------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def wait_ready(self, timeout: float = 10.0) -> bool:
        return self._ready.wait(timeout)

    def run(self, install_signals: bool = True) -> None:
        """Open the session, serve until stopped (SIGINT/SIGTERM or `stop()`), then close everything."""
        with stop_signals(self._stop, install_signals):
            limits = self._open()
            try:
                self._begin()
                self._loop()
            finally:
                self._end(limits)

    @classmethod
    def instances_from_args(cls, args: Any) -> list[Service]:
        """The services one `intap <name>` process runs (one; `intap sim --cells N`: N)."""
        from_args = getattr(cls, "from_args", None)
        return [from_args(args) if from_args else cls(settings_from_args(args))]

    def _open(self) -> Any:
        """Open the session; the native pools' limit while serving (None where the process is not the service's)."""
        self.session = open_session(self.settings)
        # a process-wide setting: only for a service that owns its process (not one of several in a test's threads)
        own_process = threading.current_thread() is threading.main_thread()
        return threadpool_limits(self.native_threads) if self.native_threads and own_process else None

    def _begin(self) -> None:
        assert self.session is not None
        self._declared.append(self.session.liveliness().declare_token(keys.service_token(self.name)))
        self.queryable(keys.service_health(self.name), lambda args, key: self.health())
        self.setup()
        self.log.info("%s up (namespace %s)", self.name, self.settings.namespace or "-")
        self._ready.set()

    def _end(self, limits: Any) -> None:
        if limits is not None:
            limits.restore_original_limits()
        try:
            self.teardown()
        finally:
            for d in reversed(self._declared):
                try:
                    d.undeclare()
                except Exception:  # already gone with a closing session
                    pass
            for session in (self._keys_session, self.session):
                if session is not None:
                    session.close()
            self.log.info("%s stopped", self.name)

    def health(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "pid": os.getpid(),  # which process answers (two instances of a service share its token)
            "uptime_s": round(time.time() - self.started, 3),
            "queue": self._queue.qsize(),
            "queue_max": self._queue_max,
            "counters": dict(self.counters),
            "missing": self.missing(),
            **self.health_details(),
        }

    def _enqueue(self, item: tuple[str, Any, Any]) -> None:  # on Zenoh's threads: no blocking, no Zenoh API
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counters["dropped.queue_full"] += 1

    def _loop(self) -> None:
        next_tick = time.monotonic() + (self.tick_period or 0.0)
        while not self._stop.is_set():
            timeout = 0.1
            if self.tick_period is not None:
                timeout = max(0.0, min(timeout, next_tick - time.monotonic()))
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is not None:
                self._guard("dispatch", self._dispatch, item)
                self._watch_queue()
            if self.tick_period is not None and time.monotonic() >= next_tick:
                next_tick = _following_tick(next_tick, self.tick_period)
                self._guard("tick", self.on_tick)

    def _watch_queue(self) -> None:
        """Keep the longest backlog; log new drops (at most once a second)."""
        size = self._queue.qsize()
        self._queue_max = max(self._queue_max, size)
        dropped, (reported, at) = self.counters["dropped.queue_full"], self._dropped_logged
        if dropped > reported and time.monotonic() - at >= 1.0:
            self.log.warning("worker queue full (%d items): %d samples/queries dropped since the last report "
                             "(%d in all); the worker lags behind its inputs", self.queue_size, dropped - reported,
                             dropped)
            self._dropped_logged = (dropped, time.monotonic())

    def drain(self, max_items: int = 100_000) -> int:
        """Handle what is queued now (for services whose tick must see the latest inputs)."""
        n = 0
        while n < max_items:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            self._guard("dispatch", self._dispatch, item)
            n += 1
        return n

    def _guard(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception:
            self.counters[f"errors.{what}"] += 1
            self.log.exception("%s failed", what)
            return None

    def _dispatch(self, item: tuple[str, Any, Any]) -> None:
        kind, key, data = item
        if kind == "sample":
            self._deliver_sample(self._subs[key], *data)
        elif kind == "query":
            self._answer_query(key, data)
        elif kind == "token":
            token, sample_kind = data
            self._guard(f"handler.{key}", self._token_handlers[key], _relative(token, self.settings.namespace),
                        sample_kind == zenoh.SampleKind.PUT)
        elif kind == "alive":
            name = key.removeprefix(f"{keys.SERVICE}/")
            if name in self._alive:
                up = data == zenoh.SampleKind.PUT
                if self._alive[name] != up:
                    self.log.log(logging.INFO if up else logging.WARNING,
                                 "service %s %s", name, "is up" if up else "is gone")
                self._alive[name] = up
                self._missing_since[name] = time.monotonic()

    def _deliver_sample(self, sub: _Sub, key: str, payload: bytes) -> None:
        rel = _relative(key, self.settings.namespace)
        try:
            msg = schema.decode(rel, payload) if sub.decode else schema.unpack(payload, schema.LARGE)
        except schema.SchemaError as e:
            self._rejected(f"rejected.{rel}", f"rejected a payload on {rel}: {e}")
            return
        if sub.time_checked:
            self._clock_outcome(self._clock.offer(rel, msg["t"], (sub, msg)))
        else:
            self._handle_sample(sub, rel, msg)

    def _clock_outcome(self, out: clock.Outcome[tuple[_Sub, dict[str, Any]]]) -> None:
        """Count the clock's rejections, announce a restart, deliver the samples it took."""
        for r in out.rejected:
            self._rejected(f"rejected.{r.key}.time_{r.reason}", r.describe())
        for key, before, after in out.jumps:
            self.counters[f"time_jumps.{key}"] += 1
            self.log.info("%s: its time line moved from t=%.6g s to t=%.6g s (samples lost on the way, or the "
                          "earlier ones were off)", key, before, after)
        if out.restarted:
            self.counters["clock_restarts"] += 1
            self.log.warning("the robot's clock restarted (every robot stream went on from another time): what "
                             "belongs to the old time line is dropped")
            self._guard("clock_restart", self.on_clock_restart)
        for rel, (sub, msg) in out.accepted:
            self._handle_sample(sub, rel, msg)

    def _rejected(self, counter: str, text: str) -> None:
        self.counters[counter] += 1
        if self.counters[counter] <= 10 or self.counters[counter] % 1000 == 0:
            self.log.warning("%s", text)

    def _handle_sample(self, sub: _Sub, rel: str, msg: dict[str, Any]) -> None:
        self.counters[f"received.{rel}"] += 1
        msg["_key"] = rel
        self._guard(f"handler.{sub.key}", sub.handler, msg)

    def _answer_query(self, key: str, query: zenoh.Query) -> None:
        q = self._queryables[key]
        rel = _relative(str(query.key_expr), self.settings.namespace)
        keep = False
        as_json = wants_json(query)
        try:
            args, reply_key = self._checked_args(q, rel, query)
            if q.deferred:
                q.handler(args, rel, Responder(query, self.counters, key, reply_key, as_json))
                keep = True
                return
            reply = q.handler(args, rel)
            payload, encoding = reply_payload(reply, as_json)
            query.reply(reply_key, payload, encoding=encoding)
            self.counters[f"queries.{key}"] += 1
        except (QueryError, schema.SchemaError) as e:
            code = e.code
            self.counters[f"query_errors.{key}"] += 1
            self.log.info("query %s refused: %s", rel, e)
            payload, encoding = reply_payload({"error": code, "message": str(e)}, as_json)
            query.reply_err(payload, encoding=encoding)
        except Exception as e:
            self.counters[f"errors.query.{key}"] += 1
            self.log.exception("query %s failed", rel)
            payload, encoding = reply_payload({"error": "internal", "message": f"{type(e).__name__}: {e}"}, as_json)
            query.reply_err(payload, encoding=encoding)
        finally:
            if not keep:
                query.drop()

    def _checked_args(self, q: _Queryable, rel: str, query: zenoh.Query) -> tuple[dict[str, Any], str]:
        """The query's arguments as its schema has checked them, and the concrete key to reply on; QueryError
        (counted in `refused.<code>`) for a wildcard it must not answer, a payload over its cap, bad arguments.

        The payload's length is all that is read of it before the cap is passed: the worker runs the command
        loops of the services too, and copying or decoding a large payload would hold it (and the GIL)."""
        try:
            wild = "*" in rel
            if wild and (q.acts or "*" in q.key):
                # an acting queryable's session has no namespace: its query's key is the one the client sent
                sent = str(query.key_expr) if q.acts else self._full_key(rel)
                why = "acts, so it answers only a query on its exact key" if q.acts else "answers one key at a time"
                raise QueryError("wildcard", f"{q.key} {why}, not the wildcard '{sent}': query {self._exact(q)}")
            name = q.key if wild else rel
            checks = schema.args_schema(q.args, name)
            size = len(query.payload) if query.payload is not None else 0
            if size > checks.max_bytes:
                raise QueryError("too_large", f"{name} takes no payload; got {size} bytes" if not checks.max_bytes
                                 else f"{name}: a payload of {size} bytes is over its limit of {checks.max_bytes}")
            args = schema.query_map(query.payload.to_bytes(), checks.max_bytes) if size else {}
            params = query.parameters
            if params:
                text = str(params)
                if len(text) > schema.SELECTOR_BYTES:
                    raise QueryError("too_large", f"{name}: selector parameters of {len(text)} characters are over "
                                                  f"the limit of {schema.SELECTOR_BYTES}")
                for k, v in selector_pairs(text):
                    if k == FORMAT_PARAMETER:  # how to reply (`wants_json`), not an argument
                        if v not in REPLY_FORMATS:
                            raise QueryError("bad_request", f"{name}: format={v[:40]!r} is not one of "
                                                            f"{', '.join(REPLY_FORMATS)}")
                        continue
                    if k not in args:
                        args[k] = checks.from_text(k, v)
            args = checks(args, name)
        except (QueryError, schema.SchemaError) as e:
            self.counters[f"refused.{e.code}"] += 1
            raise
        concrete = q.key if "*" not in q.key else rel
        return args, self._full_key(concrete) if q.acts else concrete

    def _full_key(self, key: str) -> str:
        """`key` as a client outside the namespace writes it."""
        ns = self.settings.namespace.strip("/")
        return f"{ns}/{key}" if ns and not key.startswith(ns + "/") else key

    def _exact(self, q: _Queryable) -> str:
        """What to query instead of a wildcard, in words."""
        if "*" not in q.key:
            return f"'{self._full_key(q.key)}'"
        if isinstance(q.args, Mapping):
            prefix = self._full_key(q.key).rsplit("/", 1)[0]
            return f"'{prefix}/<op>', <op> one of {', '.join(q.args)}"
        return f"'{self._full_key(q.key)}' with a name in place of the *"


def _relative(key: str, namespace: str) -> str:
    ns = namespace.strip("/")
    return key[len(ns) + 1:] if ns and key.startswith(ns + "/") else key


def selector_pairs(text: str) -> list[tuple[str, str]]:
    """The `name=value` pairs of a selector's parameters, separated by `;` (Zenoh's separator) or `&` (as in a
    URL, which people type: `graph/edit/relabel?index=1&label=slide`); the first of a repeated name counts."""
    out: list[tuple[str, str]] = []
    seen: set[str] = set()
    for part in re.split(r"[;&]", text):
        name, _, value = part.partition("=")
        if name and name not in seen:
            seen.add(name)
            out.append((name, value))
    return out


def call(session: zenoh.Session, key: str, args: dict[str, Any] | None = None,
         timeout: float = 5.0) -> dict[str, Any]:
    """Query `key` with a msgpack map (no payload for no arguments) and return the first reply's map; RemoteError
    on error/no reply."""
    started = time.monotonic()
    replies = session.get(key, payload=schema.pack(args) if args else None, timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            out = schema.unpack(reply.ok.payload.to_bytes(), schema.LARGE)
            out.pop("v", None)
            return out
        raw = reply.err.payload.to_bytes()
        try:
            err = schema.unpack(raw, schema.LARGE)
            raise RemoteError(str(err.get("error", "error")), str(err.get("message", "")))
        except schema.SchemaError:
            text = raw.decode("utf-8", "replace")
            raise RemoteError("timeout" if "imeout" in text else "error", text) from None
    waited = time.monotonic() - started
    if waited < min(timeout, 1.0) * 0.5:  # the query ended at once: nothing that answers it was reached
        raise RemoteError("no_reply", f"nothing answers {key} (the query ended after {waited:.2f} s: no service "
                                      "serving it is running, or the router's access control denies this "
                                      "identity that key)")
    raise RemoteError("no_reply", f"no reply on {key} within {waited:.0f} s: the service that serves it did not "
                                  "answer in time (busy or stuck: see its log), or access control held the reply")


def subscribe_valid(session: zenoh.Session, key: str, on_msg: Callable[[dict[str, Any]], None]) -> Any:
    """Client side: call `on_msg(msg)` with each payload on `key` that passes its schema (others are skipped).

    Returns the subscriber (undeclare it when done). The callback runs on Zenoh's thread: keep it short.
    """
    def on_sample(sample: zenoh.Sample) -> None:
        try:
            msg = schema.decode(key, sample.payload.to_bytes())
        except schema.SchemaError:
            return
        on_msg(msg)
    return session.declare_subscriber(key, on_sample)


@contextlib.contextmanager
def hold_operator_token(session: zenoh.Session, who: str = "client") -> Iterator[str]:
    """Hold a fresh operator token `operator/<id>` on `session` while the block lasts; yields the id to pass as
    `executor/run`'s `operator`. The run's robot holds when the token goes (the block ends, the process dies
    or its link is lost)."""
    operator = f"{re.sub(r'[^A-Za-z0-9_.~-]', '-', who)[:48]}-{os.getpid()}-{secrets.token_hex(4)}"
    token = session.liveliness().declare_token(keys.operator_token(operator))
    try:
        yield operator
    finally:
        try:
            token.undeclare()
        except Exception:  # already gone with a closed session
            pass


def alive_services(session: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """Names of the services whose liveliness token is present now."""
    names = []
    for reply in session.liveliness().get(f"{keys.SERVICE}/*", timeout=timeout):
        if reply.ok is not None:
            names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return sorted(set(names))


@contextlib.contextmanager
def stop_signals(stop: threading.Event, install: bool = True) -> Iterator[None]:
    """SIGINT and SIGTERM set `stop` while inside, the handlers before restored after (only the main thread
    may install handlers: elsewhere, or with `install` false, nothing changes). The one way a service, `intap
    up`, `intap router`, `intap record` and the other long-running commands stop cleanly."""
    if not install or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _following_tick(due: float, period: float) -> float:
    """The tick after the one `due` now; a loop that fell more than a second behind does not catch up."""
    due += period
    return time.monotonic() + period if due < time.monotonic() - 1.0 else due


def serve_together(services: Sequence[Service], install_signals: bool = True) -> None:
    """Serve several services from this thread with one loop, until SIGINT/SIGTERM or any one's `stop()`.

    Each keeps its own session, namespace, inputs, ticks and health; one wake-up serves them all: their
    queued inputs are handled, then the ticks that are due run. Inputs wait for the group's next wake-up (at
    most the shortest tick period, 0.1 s without ticks). For many services that are light each (`intap sim
    --cells N`): with ten simulated cells in one process the ten-cell load took 120-161 % of a core and held
    the latency target in 8 of 10 runs, with ten sim processes 162-180 % and 0 of 6
    (docs/contract-extensions.md "Load")."""
    stop = threading.Event()
    opened: list[tuple[Service, Any]] = []
    with stop_signals(stop, install_signals):
        _serve_group(services, stop, opened)


def _serve_group(services: Sequence[Service], stop: threading.Event, opened: list[tuple[Service, Any]]) -> None:
    try:
        for svc in services:
            opened.append((svc, svc._open()))
            svc._begin()
        due = {id(s): time.monotonic() + s.tick_period for s in services if s.tick_period is not None}
        while not stop.is_set() and not any(s._stop.is_set() for s in services):
            for svc in services:
                if svc.drain():
                    svc._watch_queue()
            for svc in services:
                if svc.tick_period is not None and time.monotonic() >= due[id(svc)]:
                    due[id(svc)] = _following_tick(due[id(svc)], svc.tick_period)
                    svc._guard("tick", svc.on_tick)
            wake = min(due.values(), default=time.monotonic() + 0.1)
            stop.wait(max(0.0, min(0.1, wake - time.monotonic())))
    finally:
        for svc, limits in reversed(opened):
            svc._end(limits)
