"""Asyncio websocket policy server: one protocol per server, requests batched across clients.

Each connection is served by its own coroutine (request -> reply in order). Decoding
(JSON / msgpack, host resize) runs in decoder processes (`decode_workers`; 0: threads of this
process), so parsing a large request (seconds of CPU, much of it holding the GIL) never competes
with the event loop: `/healthz`, pings and other clients stay responsive. Prompt checks run in a
thread; inference in one device thread fed by a `Batcher`: observations that arrive within
`batch_wait_ms` of each other (up to the largest compiled bucket) run as one batch. A slow or dead
client only blocks its own coroutine; a malformed request gets an error reply and the connection
stays open. `GET /healthz` answers JSON (status, counters).

Exposure: binds 127.0.0.1 unless told otherwise; with a `token` every websocket handshake must carry
it (`Authorization: Bearer <token>` or `?token=<token>`; `/healthz` stays open); keep-alive pings
drop dead peers; messages above `max_message` bytes close the connection (code 1009).
permessage-deflate is declined unless `compression="deflate"`: websockets inflates a message on the
event loop, which then stalls (about a second for a 40 MB JSON request) everything else.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import json
import logging
import multiprocessing
import threading
import time
import urllib.parse
from http import HTTPStatus

import websockets
from websockets.asyncio.server import serve

from evojax.serving import protocols as P
from evojax.serving.policy import Policy, RequestError, is_empty_prompt

log = logging.getLogger("evojax.serving")
MB = 1_000_000  # the reference server accepts messages up to 100 MB: --max-message-mb 100
# a 448² three-view reference request is 9.5 MB of JSON; msgpack carries raw uint8 (RequestSpec caps
# the observations per request)
DEFAULT_MAX_MESSAGE_MB = {"reference": 32, "msgpack": 64}
DEFAULT_MAX_QUEUE = 128  # observations queued or running (a 448² three-view one decodes to 1.8 MB)
DEFAULT_MAX_CONNECTIONS = 256
DEFAULT_IDLE_TIMEOUT_S = 600.0
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def token_matches(token: str, authorization: str | None, query: str) -> bool:
    """Whether a handshake carries `token`:
    header 'Authorization: Bearer <token>' or query ?token=."""
    given = list(urllib.parse.parse_qs(query).get("token", []))
    if authorization and authorization[:7].lower() == "bearer ":
        given.append(authorization[7:].strip())
    return any(hmac.compare_digest(g.encode(), token.encode()) for g in given)


class ServerBusy(RequestError):
    """The server holds as many observations as `max_queue` allows: retry later."""


class Batcher:
    """Queues observations; a worker runs them through `policy.infer` in batches.

    `max_queue`: most observations queued or running at once (0: no bound); a request that would
    exceed it raises ServerBusy, so memory stays bounded whatever the clients send."""

    def __init__(self, policy: Policy, batch_wait_ms: float = 2.0, max_queue: int = 0):
        self.policy, self.wait_s = policy, batch_wait_ms / 1e3
        self.max_batch = policy.batch_sizes[-1]
        self.max_queue = int(max_queue)
        self.pending = 0  # observations submitted and not answered yet
        self.queue: asyncio.Queue | None = None
        self.device = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="evojax-device")
        self.batches = 0

    async def submit(self, observations) -> list:
        """-> [(actions (H, D), timing), ...] in order; raises what inference raised, ServerBusy
        when the queue is full."""
        n = len(observations)
        if self.max_queue and self.pending + n > self.max_queue:
            raise ServerBusy(
                f"busy: {self.pending} observations queued or running, this request's {n} would "
                f"pass the server's bound of {self.max_queue} (--max-queue); retry later"
            )
        loop = asyncio.get_running_loop()
        self.pending += n
        try:
            futs = []
            for o in observations:
                f = loop.create_future()
                await self.queue.put((o, f, time.perf_counter()))
                futs.append(f)
            return await asyncio.gather(*futs)
        finally:
            self.pending -= n

    async def run(self):
        self.queue = asyncio.Queue()
        loop = asyncio.get_running_loop()
        while True:
            items = [await self.queue.get()]
            deadline = loop.time() + self.wait_s
            while len(items) < self.max_batch:
                try:
                    items.append(self.queue.get_nowait())
                    continue
                except asyncio.QueueEmpty:
                    pass
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    items.append(await asyncio.wait_for(self.queue.get(), left))
                except TimeoutError:
                    break
            items = [it for it in items if not it[1].done()]  # callers that went away
            if items:
                await self._infer(items)

    async def _infer(self, items) -> None:
        """Runs `items` as one batch and resolves their futures. A batch of several that fails is
        run again one observation at a time, so an observation that breaks it (whatever the checks
        before batching missed) fails its own request only."""
        loop = asyncio.get_running_loop()
        t_start = time.perf_counter()
        try:
            actions, timing = await loop.run_in_executor(
                self.device, self.policy.infer, [it[0] for it in items]
            )
        except Exception as e:
            if len(items) == 1:
                if not items[0][1].done():
                    items[0][1].set_exception(e)
                return
            log.warning(
                "a batch of %d observations failed (%s: %s); running them one at a time",
                len(items),
                type(e).__name__,
                e,
            )
            for it in items:
                if not it[1].done():
                    await self._infer([it])
            return
        self.batches += 1
        for i, (_, f, t_q) in enumerate(items):
            if not f.done():
                f.set_result(
                    (
                        actions[i],
                        {**timing, "queue_ms": 1e3 * (t_start - t_q), "batch_size": len(items)},
                    )
                )


class PolicyServer:
    """Serves `policy` over websockets with protocol 'reference' or 'msgpack'.

    token: required at the handshake when set (None: none required). max_message: bytes (None: the
    protocol's `DEFAULT_MAX_MESSAGE_MB`). ping_interval / ping_timeout: seconds (None: no pings).
    decode_workers: decoder processes (0: decode in threads of this process; a script that starts a
    server with decoder processes must do so under `if __name__ == "__main__":`, as
    multiprocessing's spawn re-imports it).
    compression: None or "deflate" (offer permessage-deflate).
    Memory and connection bounds (0 or None: none): max_request_mb, what one request may decode to
    (its views resized); min_image_size, the smallest image side accepted; max_queue, observations
    queued or running across clients (beyond it a request gets a "busy" error reply);
    max_connections, open websocket connections (beyond it a new one is closed with code 1013 and
    a reason saying so; /healthz is answered regardless); idle_timeout_s, a connection that sends
    nothing for that long is closed."""

    def __init__(
        self,
        policy: Policy,
        protocol: str = "reference",
        host: str = "127.0.0.1",
        port: int = 9000,
        batch_wait_ms: float = 2.0,
        decode_workers: int = 2,
        *,
        token: str | None = None,
        max_message: int | None = None,
        max_observations: int = P.MAX_OBSERVATIONS,
        ping_interval: float | None = 20.0,
        ping_timeout: float | None = 60.0,
        compression: str | None = None,
        max_request_mb: float = P.MAX_REQUEST_MB,
        min_image_size: int = P.MIN_IMAGE_SIZE,
        max_queue: int = DEFAULT_MAX_QUEUE,
        max_connections: int = DEFAULT_MAX_CONNECTIONS,
        idle_timeout_s: float | None = DEFAULT_IDLE_TIMEOUT_S,
    ):
        if protocol not in P.PROTOCOLS:
            raise ValueError(f"protocol: expected one of {P.PROTOCOLS}, got {protocol!r}")
        if max_observations < 1:
            raise ValueError(f"max_observations: expected a positive int, got {max_observations}")
        if token is not None and not token:
            raise ValueError("token: an empty token would admit everyone; pass None for no token")
        self.policy, self.protocol, self.host, self.port = policy, protocol, host, port
        self.token = token
        default_max = DEFAULT_MAX_MESSAGE_MB[protocol] * MB
        self.max_message = int(max_message if max_message is not None else default_max)
        self.ping_interval, self.ping_timeout = ping_interval, ping_timeout
        if compression not in (None, "deflate"):
            raise ValueError(f"compression: expected None or 'deflate', got {compression!r}")
        self.compression = compression
        if max_queue and max_queue < max_observations:
            raise ValueError(
                f"max_queue {max_queue} < max_observations {max_observations}: a full request "
                "could never be served"
            )
        if max_request_mb is not None and max_request_mb <= 0:
            raise ValueError(f"max_request_mb: expected a positive number, got {max_request_mb}")
        self.max_connections = int(max_connections or 0)
        self.idle_timeout_s = float(idle_timeout_s) if idle_timeout_s else None
        self.spec = P.RequestSpec.of(
            policy,
            max_observations=int(max_observations),
            max_decoded_bytes=int(max_request_mb * MB) if max_request_mb else 2**62,
            min_image_size=max(1, int(min_image_size or 1)),
        )
        self.batcher = Batcher(policy, batch_wait_ms, max_queue=int(max_queue or 0))
        self.decode_workers = int(decode_workers)
        self.decode = self._decoder_pool()
        self.check = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="evojax-check")
        self.stats = {
            "requests": 0,
            "errors": 0,
            "connections": 0,
            "open_connections": 0,
            "rejected_connections": 0,
            "refused_connections": 0,  # over max_connections
            "idle_closed": 0,
            "busy": 0,  # requests answered "busy" (max_queue)
            "empty_prompts": 0,
        }
        self._server = None
        self._loop = None
        self._thread = None
        self._ready = threading.Event()
        self._error: Exception | None = None
        self._metadata = P.metadata_message(policy) if protocol == "msgpack" else None

    def _decoder_pool(self) -> concurrent.futures.Executor:
        if self.decode_workers <= 0:
            return concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="evojax-decode")
        # spawn: a forked child of a process running JAX's threads can deadlock
        return concurrent.futures.ProcessPoolExecutor(
            self.decode_workers, mp_context=multiprocessing.get_context("spawn")
        )

    async def _decode(self, message):
        """message -> (observations, request id, decode_ms) in the decoder pool (restarted if it
        died)."""
        loop = asyncio.get_running_loop()
        pool = self.decode
        try:
            return await loop.run_in_executor(
                pool, P.decode_request, self.protocol, message, self.spec
            )
        except concurrent.futures.process.BrokenProcessPool as e:
            if self.decode is pool:
                log.error(
                    "a decoder process died (out of memory on a large request?); "
                    "restarting the pool"
                )
                self.decode = self._decoder_pool()
                pool.shutdown(wait=False, cancel_futures=True)
            raise RuntimeError("the decoder process died while decoding this request") from e

    # --------------------------------------------------------------------------------- handlers

    def _process_request(self, connection, request):
        """Handshake hook: answers /healthz, refuses websocket handshakes without the token."""
        path, _, query = request.path.partition("?")
        if path == "/healthz":
            body = json.dumps(
                {
                    "status": "ok",
                    "protocol": self.protocol,
                    "batches": self.batcher.batches,
                    "queued_observations": self.batcher.pending,
                    "compile_s": self.policy.compile_s,
                    **self.stats,
                }
            )
            resp = connection.respond(HTTPStatus.OK, body + "\n")
            resp.headers["Content-Type"] = "application/json"
            return resp
        auth = request.headers.get("Authorization")
        if self.token is not None and not token_matches(self.token, auth, query):
            self.stats["rejected_connections"] += 1
            log.warning(
                "refused a connection from %s: missing or wrong token", connection.remote_address
            )
            return connection.respond(
                HTTPStatus.UNAUTHORIZED,
                "missing or wrong token: send the header 'Authorization: Bearer "
                "<token>' or connect to ws://host:port/?token=<token>\n",
            )
        return None

    def _validate(self, obs):
        """Runs in a thread: policy checks and prompt tokenization (cached) of decoded
        observations."""
        for i, o in enumerate(obs):
            self.policy.validate(o, f"observations[{i}]" if len(obs) > 1 else "observation")

    async def _reply(self, message, conn: dict) -> str | bytes:
        loop = asyncio.get_running_loop()
        t0 = time.perf_counter()
        rid = None
        try:
            obs, rid, _ = await self._decode(message)
            await loop.run_in_executor(self.check, self._validate, obs)
            # with the transfers to and from the decoder
            decode_ms = 1e3 * (time.perf_counter() - t0)
            self._count_empty_prompts(obs, conn)
            results = await self.batcher.submit(obs)
        except RequestError as e:
            self.stats["errors"] += 1
            if isinstance(e, ServerBusy):
                self.stats["busy"] += 1
            msg = str(e)
            rid = rid if rid is not None else e.request_id
            return (
                P.reference_error(msg)
                if self.protocol == "reference"
                else P.msgpack_error(msg, rid)
            )
        except Exception as e:
            self.stats["errors"] += 1
            log.exception("inference failed")
            msg = f"internal error: {type(e).__name__}: {e}"
            return (
                P.reference_error(msg)
                if self.protocol == "reference"
                else P.msgpack_error(msg, rid)
            )
        self.stats["requests"] += 1
        if self.protocol == "reference":
            return P.encode_reference_reply(results[0][0])
        import numpy as np

        actions = np.stack([r[0] for r in results])
        t = results[0][1]
        timing = {
            "decode_ms": decode_ms,
            "queue_ms": max(r[1]["queue_ms"] for r in results),
            "prepare_ms": t["prepare_ms"],
            "device_ms": t["device_ms"],
            "post_ms": t["post_ms"],
            "batch_size": t["batch_size"],
            "total_ms": 1e3 * (time.perf_counter() - t0),
        }
        return P.msgpack_reply(actions, timing, rid)

    def _count_empty_prompts(self, obs, conn: dict) -> None:
        n = sum(1 for o in obs if is_empty_prompt(o.prompt))
        if n:
            self.stats["empty_prompts"] += n
            if not conn["warned_empty"]:
                conn["warned_empty"] = True
                log.warning(
                    "connection %s sent an empty instruction: served with the empty prompt, "
                    "as the reference does (--strict-prompts rejects them; warned once per "
                    "connection)",
                    conn["peer"],
                )

    async def _handle(self, ws):
        if self.max_connections and self.stats["open_connections"] >= self.max_connections:
            self.stats["refused_connections"] += 1
            log.warning(
                "refused a connection from %s: %d open (--max-connections)",
                ws.remote_address,
                self.max_connections,
            )
            # 1013: try again later (the reason must fit in 123 bytes)
            await ws.close(
                1013,
                f"server full: {self.max_connections} connections open "
                f"(--max-connections {self.max_connections}); try again later",
            )
            return
        self.stats["connections"] += 1
        self.stats["open_connections"] += 1
        conn = {"peer": ws.remote_address, "warned_empty": False}
        try:
            if self._metadata is not None:
                await ws.send(self._metadata)
            while True:
                try:
                    message = await asyncio.wait_for(ws.recv(), self.idle_timeout_s)
                except TimeoutError:
                    self.stats["idle_closed"] += 1
                    await ws.close(
                        1000,
                        f"idle for {self.idle_timeout_s:g} s: closed (--idle-timeout-s)",
                    )
                    break
                reply = await self._reply(message, conn)
                await ws.send(reply)
        except websockets.exceptions.ConnectionClosed:
            pass
        finally:
            self.stats["open_connections"] -= 1

    # --------------------------------------------------------------------------------- lifecycle

    async def serve_forever(self, ready: threading.Event | None = None):
        self._loop = asyncio.get_running_loop()
        worker = asyncio.create_task(self.batcher.run())
        await asyncio.sleep(0)
        # start the decoder processes now, not on the first request
        try:
            await asyncio.gather(
                *[
                    self._loop.run_in_executor(self.decode, P.decode_reference, "{}")
                    for _ in range(max(self.decode_workers, 1))
                ]
            )
        except concurrent.futures.process.BrokenProcessPool as e:
            worker.cancel()
            raise RuntimeError(
                "the decoder processes failed to start: a script that starts a "
                "PolicyServer must do so under `if __name__ == '__main__':` "
                "(multiprocessing's spawn re-imports it), or pass decode_workers=0"
            ) from e
        async with serve(
            self._handle,
            self.host,
            self.port,
            max_size=self.max_message,
            ping_interval=self.ping_interval,
            ping_timeout=self.ping_timeout,
            compression=self.compression,
            process_request=self._process_request,
        ) as server:
            self._server = server
            self.port = server.sockets[0].getsockname()[1]
            log.info(
                "evojax %s server on ws://%s:%d (messages up to %.1f MB, %s)",
                self.protocol,
                self.host,
                self.port,
                self.max_message / MB,
                "token required" if self.token else "no token",
            )
            self._warn_fd_limit()
            if self.host not in LOOPBACK:
                log.warning(
                    "listening on %s: reachable from other machines%s",
                    self.host or "all interfaces",
                    ""
                    if self.token
                    else "; no token is set, so anyone who can reach port "
                    f"{self.port} can drive this policy (--token or ${P.TOKEN_ENV})",
                )
            self._ready.set()
            if ready is not None:
                ready.set()
            try:
                await server.serve_forever()
            finally:
                worker.cancel()

    def _warn_fd_limit(self) -> None:
        """A warning when --max-connections leaves too few of the process's file descriptors for
        /healthz, the decoders and new handshakes (each connection holds one)."""
        try:
            import resource

            soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        except (ImportError, OSError, ValueError):
            return
        if soft == resource.RLIM_INFINITY:
            return
        if not self.max_connections or self.max_connections > soft - 64:
            log.warning(
                "--max-connections %s with an open-file limit of %d (ulimit -n): near the limit, "
                "/healthz and new clients time out; lower --max-connections or raise the limit",
                self.max_connections or "unbounded",
                soft,
            )

    def start(self) -> PolicyServer:
        """Serve in a background thread (tests, benchmarks, in-process eval);
        returns when listening."""
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main_quiet()), daemon=True)
        self._thread.start()
        if not self._ready.wait(60):
            raise RuntimeError("server did not start")
        if self._error is not None:
            raise self._error
        return self

    async def _main_quiet(self):
        try:
            await self.serve_forever()
        except asyncio.CancelledError:
            pass
        except Exception as e:
            self._error = e
            self._ready.set()

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"ws://{host}:{self.port}"

    def stop(self):
        if self._server is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._server.close)
        if self._thread is not None:
            self._thread.join(10)
        # joined: a decoder pool left shutting down races the interpreter's exit, which then
        # prints `Exception ignored ... OSError: [Errno 9] Bad file descriptor` (CPython gh-125451)
        self.decode.shutdown(wait=True, cancel_futures=True)
        self.check.shutdown(wait=False)
        self.batcher.device.shutdown(wait=False)
