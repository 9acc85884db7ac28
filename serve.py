"""Deployment: a trained run served over a websocket with openpi's policy-server protocol
(inference as in paper Sec. 2.4, Eq. 8: o_t -> (Q, p) -> A_t from one pass of E per chunk), so the
unmodified `openpi-client` drives it. Keys, types and limits in full: docs/serving.md.

  * the wire       msgpack with openpi's numpy maps (``pack``, ``unpack``); on connect, the metadata dict
  * per request    observation/{head_image, wrist_image, state}, prompt -> actions (H, d_a), the plan
  * errors         one text frame "error: <field>: <what is wrong>", then the connection closes
                   (1008 bad request, 1009 too big, 1011 internal); the server goes on serving
  * GET /healthz   200 OK
  * noise          each connection's generator is seeded by --seed (simulate.py seeds each episode's by
                   --seed and its world seed: noise_seed)

Usage:
    python serve.py --run runs/default/actions/phaseplan/seed0 [--port 8000] [--host 127.0.0.1]
    python serve.py --run phaseplan --preset default          # a method name: <runs>/<preset>/actions/<name>/seed<seed>
    python simulate.py --policy ws://127.0.0.1:8000           # closed loop through the server
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path

import msgpack
import numpy as np
import torch
import websockets
from websockets.asyncio.server import serve
from websockets.frames import CloseCode
from websockets.sync.client import connect

import data
import flags
import phaseplan as pp
import trainer
from flags import FlagError, opt

HEAD, WRIST, STATE, PROMPT = "observation/head_image", "observation/wrist_image", "observation/state", "prompt"
OBSERVATION_KEYS = (HEAD, WRIST, STATE, PROMPT)
HEAD_PAST = "observation/head_image_past"  # the head view ModelConfig.history frames earlier (the belt speed's)
# The flow's starting noise eps ~ N(0, I) is scaled by this when a policy drives a robot: 1 samples the
# learned distribution, as the paper; below 1 the flow starts nearer the noise's mean (0: deterministic).
NOISE_SCALE = 1.0
PLAN_KEYS = {"ordered": ["phase_plan", "phase_probs"], "window_histogram": ["phase_histogram"], None: []}  # per planner
log = logging.getLogger("serve")


@dataclass
class PolicyFlags:
    """Which trained run a script loads and how it samples each chunk: serve.py's flags, and
    simulate.py's (simulate.SimulateConfig adds its own)."""

    runs: str = opt("runs", "root of the run folders (a method name is <runs>/<preset>/actions/<name>/seed<k>)")
    preset: str = opt("default", "preset folder under --runs (with a method name)")
    noise_scale: float = opt(NOISE_SCALE, "the flow starts from N(0, I) noise times this (client and server alike)")
    device: str = opt("cpu", "where the model runs", ("cpu", "cuda"))


@dataclass
class ServeConfig(PolicyFlags):
    """serve.py's flags: the run, its noise seed, and the server's address and limits."""

    run: str = opt("", "a stage-2 run folder, or a method name (<runs>/<preset>/actions/<name>/seed<seed>)")
    seed: int = opt(0, "noise seed of every connection (simulate.py's --policy-seed); with a method name also seed<k>")
    host: str = opt("127.0.0.1", "address to bind: 127.0.0.1 = this machine only, 0.0.0.0 = the lab network")
    port: int = opt(8000, "TCP port (0 = any free port, printed)")
    max_message_mb: float = opt(16.0, "larger requests get a text error (frames over twice this are not read at all)")
    max_connections: int = opt(16, "clients served at once; more get 'server busy'")


NOISE_SCALE_RULE = (lambda v: isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, "a finite number >= 0")
SEED_RULE = (lambda v: v >= 0, ">= 0")  # a world or noise seed (numpy's SeedSequence, torch's manual_seed)
POLICY_RULES = {  # PolicyFlags' field -> (test, what it must be): flags.check
    "noise_scale": NOISE_SCALE_RULE,
    "device": (lambda v: v == "cpu" or torch.cuda.is_available(), "cpu: no CUDA device on this machine"),
}
FLAG_RULES = {  # ServeConfig's own fields, checked with POLICY_RULES before the run is loaded
    "seed": SEED_RULE,
    "port": (lambda v: 0 <= v <= 65535, "in 0..65535"),
    "max_message_mb": (lambda v: 0 < v <= 1024, "in (0, 1024]"),
    "max_connections": (lambda v: v >= 1, ">= 1"),
}


class ServeError(RuntimeError):
    """A run cannot be served, or a client's server is unreachable or answered with an error."""


class RequestError(ValueError):
    """A client's message is not a valid observation: one line naming the field."""


class MessageTooBig(RequestError):
    """A client's message is over --max-message-mb."""


# ----------------------------------------------------------------------------- the wire: msgpack + numpy
def _encode_numpy(obj):
    """msgpack `default`: ndarrays and numpy scalars as openpi_client.msgpack_numpy writes them."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
        raise TypeError(f"cannot send dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__}")


def _decode_numpy(obj: dict):
    """msgpack `object_hook`: openpi's ndarray / numpy-scalar maps back to numpy, checked (the
    bytes come from the network): numeric dtypes only, shape and byte count consistent."""
    if b"__ndarray__" not in obj and b"__npgeneric__" not in obj:
        return obj
    try:
        dtype = np.dtype(obj[b"dtype"])
    except (KeyError, TypeError, ValueError):
        raise RequestError(f"an encoded array has no valid dtype ({obj.get(b'dtype')!r})") from None
    if dtype.kind not in "biuf":
        raise RequestError(f"an encoded array has dtype {dtype} (only bool, int, uint and float arrays are read)")
    if b"__npgeneric__" in obj:
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError):
            raise RequestError(f"an encoded {dtype} scalar holds {type(obj.get(b'data')).__name__}") from None
    shape, buf = obj.get(b"shape"), obj.get(b"data")
    if not isinstance(shape, (list, tuple)) or len(shape) > 8 or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise RequestError(f"an encoded array has an invalid shape {shape!r}")
    need = math.prod(shape) * dtype.itemsize
    if not isinstance(buf, bytes) or len(buf) != need:
        got = len(buf) if isinstance(buf, bytes) else type(buf).__name__
        raise RequestError(f"an encoded {dtype} array of shape {tuple(shape)} needs {need} bytes, got {got}")
    return np.frombuffer(buf, dtype).reshape(shape)


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_encode_numpy)


def unpack(message: bytes):
    """Decode one message; anything that is not valid msgpack raises RequestError."""
    try:
        return msgpack.unpackb(message, object_hook=_decode_numpy)
    except RequestError:
        raise
    except Exception as err:  # msgpack's own errors (ExtraData, FormatError, ValueError, ...)
        raise RequestError(f"not a msgpack message ({type(err).__name__}: {err})") from None


# ----------------------------------------------------------------------------- the policy behind the socket
def run_folder(name: str, runs: Path, preset: str, seed: int) -> Path:
    """A run folder path, or a method name -> <runs>/<preset>/actions/<name>/seed<seed>."""
    path = Path(name)
    return path if path.exists() or "/" in name else runs / preset / "actions" / name / f"seed{seed}"


def noise_seed(seed: int, episode: int | None = None) -> int:
    """The flow-noise seed of a policy at --seed `seed`: for a connection, the seed itself; for a
    closed-loop episode, mixed with its world seed, so that every episode draws its own noise and an
    episode draws the same noise in any run of the same worlds (alone, batched, in any order)."""
    return seed if episode is None else (seed * 1_000_003 + episode) % 2**63


class ServedPolicy:
    """A finished stage-2 run (trainer.load_run) answering openpi-style observation dicts: the
    fields checked, the images resized as in training (data.resize_with_pad), the state normalized,
    and one pass of E gives the chunk and the plan (PhasePlanModel.sample_actions with_plan)."""

    def __init__(self, run: trainer.LoadedRun, seed: int = 0, device: str = "cpu", noise_scale: float = NOISE_SCALE):
        if run.method.needs_ground_truth:
            raise ServeError(f"{run.folder}: {run.method.title} reads ground-truth future phases: no robot has them")
        ok, rule = NOISE_SCALE_RULE
        if not ok(noise_scale):
            raise ServeError(f"--noise-scale must be {rule}, got {noise_scale!r}")
        self.run, self.cfg, self.seed, self.device = run, run.model.cfg, seed, device
        self.noise_scale = float(noise_scale)
        self.model, self.norm = run.model, run.normalizer
        self.metadata = self._metadata()

    @classmethod
    def load(cls, folder, seed: int = 0, device: str = "cpu", noise_scale: float = NOISE_SCALE) -> "ServedPolicy":
        try:
            return cls(trainer.load_run(folder, device), seed, device, noise_scale)
        except trainer.StageError as err:
            raise ServeError(str(err)) from None

    @property
    def past_keys(self) -> tuple:
        """The earlier view the policy's belt-speed estimator reads (ModelConfig.history frames back)."""
        return (HEAD_PAST,) if self.cfg.history else ()

    def _metadata(self) -> dict:
        cfg, S = self.cfg, self.cfg.image_size
        image = f"uint8 (h, w, 3) RGB, any size: resized with padding to {S}x{S}"
        past = f"the same camera's image of {cfg.history} frames earlier (the episode's first before it)"
        return {
            "method": self.run.method.name,
            "title": self.run.method.title,
            "run": f"{self.run.folder.parent.name}/{self.run.folder.name}",
            "action_horizon": cfg.H,
            "action_dim": cfg.d_a,
            "state_dim": cfg.d_s,
            "image_size": S,
            "fps": self.run.record["dataset"]["fps"],  # the training data's control rate
            "phases": list(data.PHASES),
            "planner": self.run.method.planner,
            "observation_keys": list(OBSERVATION_KEYS + self.past_keys),
            "history": cfg.history,  # how many frames before the current head view HEAD_PAST is
            "observation_spec": {
                HEAD: image,
                WRIST: image,
                STATE: f"({cfg.d_s},) numbers, unnormalized (as the dataset's observation.state)",
                PROMPT: "str, the task instruction",
                **dict.fromkeys(self.past_keys, past),
            },
            "reply_keys": ["actions", *PLAN_KEYS[self.run.method.planner], "server_timing"],
            "noise_seed": self.seed,
            "noise_scale": self.noise_scale,
        }

    def new_generator(self, episode: int | None = None) -> torch.Generator:
        """One per connection (episode None: seeded by --seed) or per simulate episode (its world seed):
        the same stream for the same seeds."""
        return torch.Generator().manual_seed(noise_seed(self.seed, episode))

    def check(self, obs) -> tuple:
        """(head, wrist (S, S, 3) uint8, state (d_s,), prompt, head_past) or a RequestError
        naming the field."""
        if not isinstance(obs, dict):
            raise RequestError(f"expected a map of observation keys, got a msgpack {type(obs).__name__}")
        keys = OBSERVATION_KEYS + self.past_keys
        missing = [k for k in keys if k not in obs]
        if missing:
            raise RequestError(f"missing key {missing[0]!r} (an observation has {', '.join(keys)})")
        images = []
        for key in (HEAD, WRIST) + self.past_keys:
            x = obs[key]
            if not isinstance(x, np.ndarray) or x.dtype != np.uint8 or x.ndim != 3 or x.shape[2] != 3 or 0 in x.shape:
                got = f"{x.dtype} array {x.shape}" if isinstance(x, np.ndarray) else type(x).__name__
                raise RequestError(f"{key}: expected a uint8 (h, w, 3) RGB image, got {got}")
            images.append(data.resize_with_pad(x, self.cfg.image_size))
        state = obs[STATE]
        state = np.asarray(state) if isinstance(state, (np.ndarray, list, tuple)) else None
        if state is None or state.dtype.kind not in "iuf" or state.shape != (self.cfg.d_s,):
            got = f"{state.dtype} array {state.shape}" if state is not None else type(obs[STATE]).__name__
            raise RequestError(f"{STATE}: expected {self.cfg.d_s} numbers (shape ({self.cfg.d_s},)), got {got}")
        bad = int(np.sum(~np.isfinite(state)))
        if bad:
            raise RequestError(f"{STATE}: {bad} non-finite value(s) (NaN or inf)")
        if not isinstance(obs[PROMPT], str):
            raise RequestError(f"{PROMPT}: expected a str, got {type(obs[PROMPT]).__name__}")
        return images[0], images[1], state, obs[PROMPT], *images[2:]

    def infer(self, obs: dict, generator: torch.Generator) -> dict:
        """One observation dict -> the reply dict (docs/serving.md), the noise from `generator`."""
        return self.infer_many([obs], [generator])[0]

    def batch(self, observations: list) -> dict:
        """B checked observation dicts -> the model's batch on self.device (images in [-1, 1], state normalized)."""
        checked = [self.check(obs) for obs in observations]  # B x (head, wrist, state, prompt)
        image = lambda x: torch.from_numpy(np.array(x)).permute(2, 0, 1)[None].float() / 127.5 - 1  # noqa: E731
        norm = lambda state: torch.from_numpy(self.norm.normalize(state, "state").astype(np.float32))[None]  # noqa: E731
        tokens, token_mask = pp.tokenize([o[3] for o in checked], self.cfg.vocab, self.cfg.max_tokens)  # (B, L)
        batch = {
            "head": torch.cat([image(o[0]) for o in checked]),  # (B, 3, S, S)
            "wrist": torch.cat([image(o[1]) for o in checked]),
            "state": torch.cat([norm(o[2]) for o in checked]),  # (B, d_s)
            "tokens": tokens,
            "token_mask": token_mask,
        }
        if self.cfg.history:  # the head view ModelConfig.history frames earlier
            batch["head_past"] = torch.cat([image(o[4]) for o in checked])
        return {k: v.to(self.device) for k, v in batch.items()}

    def infer_many(self, observations: list, generators: list) -> list[dict]:
        """infer for B observations in one batched pass (simulate.run_policy_episodes): observation b's
        noise (1, H, d_a) from generators[b], so each gets the noise it would get alone."""
        t0 = time.perf_counter()
        batch = self.batch(observations)
        shape = (1, self.cfg.H, self.cfg.d_a)
        noise = torch.cat([torch.randn(shape, generator=g) for g in generators]).to(self.device)  # drawn on the CPU
        with torch.inference_mode():  # A: (B, H, d_a); p: the plan (planner) or the window histogram
            A, p = self.model.sample_actions(batch, noise=noise, with_plan=True, noise_scale=self.noise_scale)
        A, p = A.cpu().numpy(), None if p is None else p.float().cpu().numpy()
        replies = []
        for b in range(len(observations)):
            reply = {"actions": self.norm.unnormalize(A[b], "action")}  # (H, d_a) float32: joint targets, hand
            if self.model.planner is not None:  # (H, K)
                reply.update(phase_plan=p[b].argmax(-1).astype(np.int64), phase_probs=p[b])
            elif self.model.hist_planner is not None:  # (1, K): one histogram for the window, on every row
                reply["phase_histogram"] = np.repeat(p[b], self.cfg.H, axis=0)
            replies.append(reply)
        for reply in replies:
            reply["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - t0)}
        return replies

    def answer(self, message, generator: torch.Generator, max_bytes: int) -> bytes:
        """One websocket message -> the packed reply, or RequestError (size, msgpack, fields)."""
        if isinstance(message, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        if len(message) > max_bytes:
            raise MessageTooBig(f"{len(message):,} bytes: over the limit of {max_bytes:,} (--max-message-mb)")
        return pack(self.infer(unpack(message), generator))


# ----------------------------------------------------------------------------- the server
def _healthz(connection, request):
    """process_request hook: GET /healthz -> 200 OK without a websocket handshake (None: go on)."""
    return connection.respond(HTTPStatus.OK, "OK\n") if request.path == "/healthz" else None


async def run_server(policy, host, port, stop, on_ready, max_message_bytes=16 << 20, max_connections=16):
    """Serve until `stop` (an asyncio.Event) is set. Each connection: metadata, then request -> reply,
    with its own noise generator; inference runs in one worker thread (requests of all clients one at
    a time) while the event loop serves the others. on_ready(url) once listening (port 0: a free port)."""
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="infer")
    loop = asyncio.get_running_loop()
    active = set()

    async def handle(ws):
        peer = "%s:%s" % ws.remote_address[:2]
        try:
            if len(active) >= max_connections:
                await ws.send(f"error: server busy: {max_connections} clients connected (--max-connections)")
                await ws.close(CloseCode.TRY_AGAIN_LATER, "server busy")
                return
            active.add(ws)
            log.info("%s connected (%d open)", peer, len(active))
            generator = policy.new_generator()
            await ws.send(pack(policy.metadata))
            async for message in ws:
                try:
                    reply = await loop.run_in_executor(executor, policy.answer, message, generator, max_message_bytes)
                except RequestError as err:
                    log.warning("%s: bad request: %s", peer, err)
                    await ws.send(f"error: {err}")
                    too_big = isinstance(err, MessageTooBig)
                    await ws.close(CloseCode.MESSAGE_TOO_BIG if too_big else CloseCode.POLICY_VIOLATION, "bad request")
                    return
                except Exception as err:  # a bug or a device failure: this client learns it, the others go on
                    log.exception("%s: inference failed", peer)
                    await ws.send(f"error: internal: {type(err).__name__}: {err}")
                    await ws.close(CloseCode.INTERNAL_ERROR, "internal error")
                    return
                await ws.send(reply)
        except websockets.exceptions.ConnectionClosed as err:  # the client left, or a frame over 2x the limit
            log.info("%s: connection closed: %s", peer, err)
        finally:
            active.discard(ws)
            log.info("%s disconnected (%d open)", peer, len(active))

    limits = dict(max_size=2 * max_message_bytes, max_queue=4)  # frames over max_size are not read: closed with 1009
    try:
        async with serve(handle, host, port, process_request=_healthz, compression=None, **limits) as server:
            port = server.sockets[0].getsockname()[1]
            on_ready(f"ws://{host if ':' not in host else f'[{host}]'}:{port}")
            await stop.wait()
    finally:
        executor.shutdown(wait=True)


def serve_in_thread(policy: ServedPolicy, host: str = "127.0.0.1", port: int = 0):
    """run_server in a background thread (bench.py): returns (url, close); close() stops it."""
    loop, stop, ready = asyncio.new_event_loop(), asyncio.Event(), queue.Queue()
    server = run_server(policy, host, port, stop, ready.put)
    thread = threading.Thread(target=loop.run_until_complete, args=(server,), daemon=True)
    thread.start()
    url = ready.get(timeout=60)

    def close():
        loop.call_soon_threadsafe(stop.set)
        thread.join(30)
        loop.close()

    return url, close


# ----------------------------------------------------------------------------- the client
def to_request(obs: dict) -> dict:
    """conveyor.ConveyorWorld.observe()'s dict (head, wrist, state, instruction) -> the wire's keys."""
    request = {HEAD: obs["head"], WRIST: obs["wrist"], STATE: np.asarray(obs["state"]), PROMPT: obs["instruction"]}
    if "head_past" in obs:  # simulate.PolicyEpisode's earlier head view, for a policy with history
        request |= {HEAD_PAST: obs["head_past"]}
    return request


class WebsocketPolicy:
    """A served policy (ws://host:port) with simulate.TrainedPolicy's interface: reset(), name, H and
    predict(obs) -> (chunk (H, d_a) unnormalized, plan (H,) phase ids or None)."""

    def __init__(self, url: str, timeout: float = 60.0):
        self.url, self.timeout, self.ws, self.used = url, timeout, None, True
        self.reset()  # connects: the metadata comes first
        self.name, self.H = f"{self.metadata['method']}@{url}", int(self.metadata["action_horizon"])
        self.history = int(self.metadata.get("history", 0))  # the closed loop then sends the earlier views

    def reset(self, episode: int | None = None):
        """A fresh connection once the current one has answered anything: the server's noise restarts
        at its --seed every episode (the server does not see the episode's world seed)."""
        if not self.used:
            return
        self.close()
        try:
            self.ws = connect(self.url, compression=None, max_size=None, open_timeout=self.timeout)
        except (OSError, TimeoutError, websockets.exceptions.InvalidHandshake, websockets.exceptions.InvalidURI) as err:
            raise ServeError(f"cannot connect to {self.url}: {err}") from None
        self.metadata, self.used = self._exchange(), False

    def _exchange(self, request: dict | None = None):
        """Send `request` (None: nothing, the metadata comes first), then one reply; a text frame is an error."""
        try:
            if request is not None:
                self.ws.send(pack(request))
            message = self.ws.recv(timeout=self.timeout)
        except (websockets.exceptions.ConnectionClosed, TimeoutError) as err:
            raise ServeError(f"{self.url}: connection lost ({err})") from None
        if isinstance(message, str):
            raise ServeError(f"{self.url}: {message}")
        return unpack(message)

    def infer(self, request: dict) -> dict:
        """One request dict (the wire's keys) -> the reply dict."""
        self.used = True
        return self._exchange(request)

    def predict(self, obs: dict):
        reply = self.infer(to_request(obs))
        return reply["actions"], reply.get("phase_plan")

    def close(self):
        if self.ws is not None:
            self.ws.close()
            self.ws = None


# ----------------------------------------------------------------------------- the command line
def main(argv=None):
    cfg = flags.parse_config(ServeConfig, None, argv, __doc__.split("\n\n")[0])
    flags.check(cfg, {**POLICY_RULES, **FLAG_RULES})  # a bad flag: one line naming it, before the run is loaded
    if not cfg.run:
        raise ServeError("--run is needed: a stage-2 run folder, or a method name")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)

    folder = run_folder(cfg.run, Path(cfg.runs), cfg.preset, cfg.seed)
    policy = ServedPolicy.load(folder, cfg.seed, cfg.device, cfg.noise_scale)

    def ready(url):
        what = f"{policy.run.method.title} ({policy.run.folder}) on {url}: noise seed {cfg.seed} x {cfg.noise_scale:g}"
        print(f"serving {what}; GET /healthz; Ctrl-C stops", flush=True)

    async def serve_until_signal():
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            asyncio.get_running_loop().add_signal_handler(sig, stop.set)
        max_bytes = int(cfg.max_message_mb * (1 << 20))
        await run_server(policy, cfg.host, cfg.port, stop, ready, max_bytes, cfg.max_connections)

    try:
        asyncio.run(serve_until_signal())
    except OSError as err:  # the port is taken, the address is not this machine's, ...
        raise ServeError(f"cannot listen on {cfg.host}:{cfg.port}: {err}") from None
    print("stopped", flush=True)


if __name__ == "__main__":
    try:
        main()
    except (ServeError, FlagError) as err:
        sys.exit(f"error: {err}")
