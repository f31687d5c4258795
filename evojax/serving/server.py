"""Asyncio websocket policy server: one protocol per server, requests batched across clients.

Each connection is served by its own coroutine (request -> reply in order). Decoding (JSON / msgpack,
host resize) runs in a small thread pool, inference in one device thread fed by a `Batcher`:
observations that arrive within `batch_wait_ms` of each other (up to the largest compiled bucket) run
as one batch. A slow or dead client only blocks its own coroutine; a malformed request gets an
error reply and the connection stays open. `GET /healthz` answers JSON (status, requests, errors).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import threading
import time
from http import HTTPStatus

import websockets
from websockets.asyncio.server import serve

from evojax.serving import protocols as P
from evojax.serving.policy import Policy, RequestError

log = logging.getLogger("evojax.serving")
MAX_MESSAGE = 100_000_000  # as the reference


class Batcher:
    """Queues observations; a worker runs them through `policy.infer` in batches."""

    def __init__(self, policy: Policy, batch_wait_ms: float = 2.0):
        self.policy, self.wait_s = policy, batch_wait_ms / 1e3
        self.max_batch = policy.batch_sizes[-1]
        self.queue: asyncio.Queue | None = None
        self.device = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="evojax-device")
        self.batches = 0

    async def submit(self, observations) -> list:
        """-> [(actions (H, D), timing), ...] in order; raises what inference raised."""
        loop = asyncio.get_running_loop()
        futs = []
        for o in observations:
            f = loop.create_future()
            await self.queue.put((o, f, time.perf_counter()))
            futs.append(f)
        return await asyncio.gather(*futs)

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
                except asyncio.TimeoutError:
                    break
            items = [it for it in items if not it[1].done()]  # callers that went away
            if not items:
                continue
            t_start = time.perf_counter()
            try:
                actions, timing = await loop.run_in_executor(self.device, self.policy.infer, [it[0] for it in items])
            except Exception as e:  # noqa: BLE001 - forwarded to every waiting request
                for _, f, _ in items:
                    if not f.done():
                        f.set_exception(e)
                continue
            self.batches += 1
            for i, (_, f, t_q) in enumerate(items):
                if not f.done():
                    f.set_result((actions[i], {**timing, "queue_ms": 1e3 * (t_start - t_q), "batch_size": len(items)}))


class PolicyServer:
    """Serves `policy` over websockets with protocol 'reference' or 'msgpack'."""

    def __init__(self, policy: Policy, protocol: str = "reference", host: str = "0.0.0.0", port: int = 9000,
                 batch_wait_ms: float = 2.0, decode_threads: int = 2):
        if protocol not in P.PROTOCOLS:
            raise ValueError(f"protocol: expected one of {P.PROTOCOLS}, got {protocol!r}")
        self.policy, self.protocol, self.host, self.port = policy, protocol, host, port
        self.batcher = Batcher(policy, batch_wait_ms)
        self.decode = concurrent.futures.ThreadPoolExecutor(decode_threads, thread_name_prefix="evojax-decode")
        self.stats = {"requests": 0, "errors": 0, "connections": 0, "open_connections": 0}
        self._server = None
        self._loop = None
        self._thread = None
        self._ready = threading.Event()
        self._metadata = P.metadata_message(policy) if protocol == "msgpack" else None

    # --------------------------------------------------------------------------------- handlers

    def _health(self, connection, request):
        if request.path.split("?")[0] == "/healthz":
            body = json.dumps({"status": "ok", "protocol": self.protocol, "batches": self.batcher.batches,
                               "compile_s": self.policy.compile_s, **self.stats})
            resp = connection.respond(HTTPStatus.OK, body + "\n")
            resp.headers["Content-Type"] = "application/json"
            return resp
        return None

    def _prepare(self, message):
        """Runs in the decode pool: message -> (observations, request id, decode_ms)."""
        t0 = time.perf_counter()
        if self.protocol == "reference":
            if isinstance(message, bytes):
                message = message.decode("utf-8", errors="strict")
            obs, rid = [P.reference_observation(P.decode_reference(message), self.policy)], None
        else:
            data = P.decode_msgpack(message)
            rid = data.get("id")
            obs = P.msgpack_observations(data, self.policy)
        for i, o in enumerate(obs):
            self.policy.validate(o, f"observations[{i}]" if len(obs) > 1 else "observation")
        return obs, rid, 1e3 * (time.perf_counter() - t0)

    async def _reply(self, message) -> str | bytes:
        loop = asyncio.get_running_loop()
        t0 = time.perf_counter()
        rid = None
        try:
            obs, rid, decode_ms = await loop.run_in_executor(self.decode, self._prepare, message)
            results = await self.batcher.submit(obs)
        except (RequestError, UnicodeDecodeError) as e:
            self.stats["errors"] += 1
            msg = str(e)
            return P.reference_error(msg) if self.protocol == "reference" else P.msgpack_error(msg, rid)
        except Exception as e:  # noqa: BLE001 - the connection must survive
            self.stats["errors"] += 1
            log.exception("inference failed")
            msg = f"internal error: {type(e).__name__}: {e}"
            return P.reference_error(msg) if self.protocol == "reference" else P.msgpack_error(msg, rid)
        self.stats["requests"] += 1
        if self.protocol == "reference":
            return P.encode_reference_reply(results[0][0])
        import numpy as np
        actions = np.stack([r[0] for r in results])
        t = results[0][1]
        timing = {"decode_ms": decode_ms, "queue_ms": max(r[1]["queue_ms"] for r in results),
                  "prepare_ms": t["prepare_ms"], "device_ms": t["device_ms"], "post_ms": t["post_ms"],
                  "batch_size": t["batch_size"], "total_ms": 1e3 * (time.perf_counter() - t0)}
        return P.msgpack_reply(actions, timing, rid)

    async def _handle(self, ws):
        self.stats["connections"] += 1
        self.stats["open_connections"] += 1
        try:
            if self._metadata is not None:
                await ws.send(self._metadata)
            async for message in ws:
                reply = await self._reply(message)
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
        comp = "deflate" if self.protocol == "reference" else None
        async with serve(self._handle, self.host, self.port, max_size=MAX_MESSAGE, ping_interval=None,
                         compression=comp, process_request=self._health) as server:
            self._server = server
            self.port = server.sockets[0].getsockname()[1]
            log.info("evojax %s server on ws://%s:%d", self.protocol, self.host, self.port)
            self._ready.set()
            if ready is not None:
                ready.set()
            try:
                await server.serve_forever()
            finally:
                worker.cancel()

    def start(self) -> "PolicyServer":
        """Serve in a background thread (tests, benchmarks, in-process eval); returns when listening."""
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main_quiet()), daemon=True)
        self._thread.start()
        if not self._ready.wait(60):
            raise RuntimeError("server did not start")
        return self

    async def _main_quiet(self):
        try:
            await self.serve_forever()
        except asyncio.CancelledError:
            pass

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"ws://{host}:{self.port}"

    def stop(self):
        if self._server is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._server.close)
        if self._thread is not None:
            self._thread.join(10)
        self.decode.shutdown(wait=False)
        self.batcher.device.shutdown(wait=False)
