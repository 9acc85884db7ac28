"""serve.py over loopback: openpi's protocol (metadata first, msgpack numpy replies, text error
frames, /healthz), the unmodified openpi-client from PyPI, the same closed-loop outcomes as the
in-process policy, bad input, concurrent clients, and shutting down on SIGTERM / SIGINT. Every
wait is bounded; the server runs as `python serve.py` in a subprocess."""

import itertools
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

import serve
import simulate
from conveyor import INSTRUCTION, ConveyorWorld, WorldConfig

REPO = Path(__file__).resolve().parents[1]
CLIENT_PYTHON = REPO / ".venv-client" / "bin" / "python"
LIMIT_MB = 1.0  # the test server's --max-message-mb
TIMEOUT = 30  # seconds, for every wait on the server
LOGS = itertools.count()


def start_server(run, *flags, tmp_path):
    """`python serve.py --run RUN --port 0 ...`; returns (process, url, stdout lines) once listening."""
    # the server computes with as many threads as this process: its floats are bit-identical to ours
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    err = open(tmp_path / f"serve{next(LOGS)}.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "serve.py", "--run", str(run), "--port", "0", *flags],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
    )
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout], daemon=True).start()
    try:
        first = lines.get(timeout=TIMEOUT)
    except queue.Empty:
        proc.kill()
        pytest.fail(f"serve.py did not start in {TIMEOUT} s")
    match = re.search(r"on (ws://127\.0\.0\.1:\d+)", first)
    assert match, first
    return proc, match.group(1), lines


def cli(*argv, timeout=TIMEOUT):
    """`python *argv` in the repository: (exit status, stderr)."""
    out = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    return out.returncode, out.stderr


def stop_server(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(TIMEOUT)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def runs(reproduced):
    return reproduced[0] / "actions"


@pytest.fixture(scope="module")
def server(runs, tmp_path_factory):
    proc, url, _ = start_server(
        runs / "phaseplan" / "seed0", "--max-message-mb", str(LIMIT_MB), tmp_path=tmp_path_factory.mktemp("serve")
    )
    yield url
    stop_server(proc)


@pytest.fixture(scope="module")
def local(runs):
    """The same run in this process: the reference answers."""
    return serve.ServedPolicy.load(runs / "phaseplan" / "seed0")


def observation(k=0, size=(64, 64)):
    """A valid request; k varies images and state."""
    rng = np.random.default_rng(k)
    return {
        serve.HEAD: rng.integers(0, 256, (*size, 3), dtype=np.uint8),
        serve.WRIST: rng.integers(0, 256, (*size, 3), dtype=np.uint8),
        serve.HEAD_PAST: rng.integers(0, 256, (*size, 3), dtype=np.uint8),
        serve.STATE: (rng.uniform(-0.5, 0.5, 8) + [0, 0, 0, -2, 0, 2, 0.8, 0]).astype(np.float32),
        serve.PROMPT: INSTRUCTION,
    }


def expected(local, obs_list):
    """In-process replies to a fresh connection's requests, in order."""
    g = local.new_generator()
    return [local.infer(o, g) for o in obs_list]


def assert_same_reply(got, want):
    assert set(got) == set(want)
    for key in ("actions", "phase_plan", "phase_probs"):
        assert got[key].dtype == want[key].dtype and got[key].shape == want[key].shape, key
        np.testing.assert_array_equal(got[key], want[key])
    assert isinstance(got["server_timing"]["infer_ms"], float)


def open_socket(url):
    ws = connect(url, compression=None, max_size=None, open_timeout=TIMEOUT)
    meta = serve.unpack(ws.recv(timeout=TIMEOUT))
    return ws, meta


def test_healthz_metadata_and_replies_match_the_in_process_policy(server, local):
    with urllib.request.urlopen(server.replace("ws://", "http://") + "/healthz", timeout=TIMEOUT) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    ws, meta = open_socket(server)
    cfg = local.cfg
    assert meta["method"] == local.run.method.name and meta["planner"] == local.run.method.planner
    assert (meta["action_horizon"], meta["action_dim"], meta["image_size"]) == (cfg.H, cfg.d_a, cfg.image_size)
    assert meta["phases"] == ["WAIT", "ACT", "RELEASE", "RETURN_HOME"] and meta["fps"] == 10
    assert meta["observation_keys"] == [*serve.OBSERVATION_KEYS, serve.HEAD_PAST]
    assert meta["reply_keys"] == ["actions", "phase_plan", "phase_probs", "server_timing"]
    assert meta["noise_scale"] == local.noise_scale == serve.NOISE_SCALE
    # images of another size are resized as in training; two requests follow one noise stream
    obs = [observation(1, (120, 160)), observation(2)]
    with ws:
        for o, want in zip(obs, expected(local, obs)):
            ws.send(serve.pack(o))
            got = serve.unpack(ws.recv(timeout=TIMEOUT))
            assert_same_reply(got, want)
            assert got["actions"].shape == (cfg.H, cfg.d_a) and got["phase_probs"].shape == (cfg.H, cfg.n_phases)
            np.testing.assert_array_equal(got["phase_plan"], got["phase_probs"].argmax(-1))


def test_the_policy_asks_for_the_earlier_head_view_and_reads_it(local):
    """The belt speed's estimator reads the head view ModelConfig.history frames earlier: the metadata
    names it (and no earlier wrist view), a request without it is refused naming the key, another earlier
    view gives another chunk, and the closed loop's client learns k from the metadata and sends it."""
    policy = local
    assert policy.metadata["observation_keys"] == [*serve.OBSERVATION_KEYS, serve.HEAD_PAST]
    obs, other = observation(1), observation(2)
    with pytest.raises(serve.RequestError, match=serve.HEAD_PAST):
        policy.infer({k: v for k, v in obs.items() if k != serve.HEAD_PAST}, policy.new_generator())
    still, moved = {**obs, serve.HEAD_PAST: obs[serve.HEAD]}, {**obs, serve.HEAD_PAST: other[serve.HEAD]}
    a, b = (policy.infer(o, policy.new_generator())["actions"] for o in (still, moved))
    assert not np.array_equal(a, b)
    url, stop = serve.serve_in_thread(policy)
    try:
        client = serve.WebsocketPolicy(url)
        assert client.history == policy.metadata["history"] == policy.cfg.history > 0
        world_obs = {"head": obs[serve.HEAD], "wrist": obs[serve.WRIST], "state": obs[serve.STATE]}
        world_obs |= {"instruction": obs[serve.PROMPT], "head_past": other[serve.HEAD]}
        np.testing.assert_array_equal(client.predict(world_obs)[0], b)
        client.close()
    finally:
        stop()


def test_a_batch_of_observations_gets_the_replies_each_would_get_alone(local):
    """infer_many (simulate's batched closed loop): observation b's noise from generator b; the same
    answers as one at a time, up to the rounding of batched matrix products."""
    obs = [observation(k) for k in range(3)]
    together = local.infer_many(obs, [local.new_generator() for _ in obs])
    for o, got in zip(obs, together):
        want = local.infer(o, local.new_generator())
        np.testing.assert_allclose(got["actions"], want["actions"], rtol=0, atol=1e-4)
        np.testing.assert_allclose(got["phase_probs"], want["phase_probs"], rtol=0, atol=1e-5)


class Recorded:
    """A policy that keeps every chunk and plan it hands to the world."""

    def __init__(self, policy):
        self.policy, self.chunks = policy, []
        self.history = policy.history  # the closed loop then hands over the earlier head view

    def reset(self, episode=None):
        self.policy.reset()  # each episode on the stream at --seed alone, as a connection's (no world seed)

    def predict(self, obs):
        chunk, plan = self.policy.predict(obs)
        self.chunks.append((np.array(chunk), np.array(plan)))
        return chunk, plan


def test_closed_loop_over_the_socket_gives_the_in_process_outcomes(server, runs):
    world = ConveyorWorld(WorldConfig(max_frames=96))
    local = Recorded(simulate.TrainedPolicy(runs / "phaseplan" / "seed0", world.cfg, seed=0))
    remote = Recorded(serve.WebsocketPolicy(server, timeout=TIMEOUT))
    try:
        for seed in (100_000, 100_001):  # two episodes: the noise restarts each episode on both
            a = simulate.run_policy_episode(world, local, seed)
            b = simulate.run_policy_episode(world, remote, seed)
            assert a == b and a["frames"] > 0 and a["error"] is None
    finally:
        remote.policy.close()
    assert len(local.chunks) == len(remote.chunks) >= 4
    for (chunk_a, plan_a), (chunk_b, plan_b) in zip(local.chunks, remote.chunks):
        np.testing.assert_array_equal(chunk_a, chunk_b)  # bit for bit: same inputs, same noise
        np.testing.assert_array_equal(plan_a, plan_b)


def test_unmodified_openpi_client_and_its_action_chunk_broker(server, local, tmp_path):
    if not CLIENT_PYTHON.exists():
        msg = "no .venv-client: python3 -m venv .venv-client && .venv-client/bin/pip install -r requirements-client.txt"
        if os.environ.get("CI"):
            pytest.fail(msg + " (.ci/run makes it)")
        pytest.skip(msg)
    o = observation(3, (224, 224))
    np.savez(
        tmp_path / "obs.npz",
        head=o[serve.HEAD],
        wrist=o[serve.WRIST],
        head_past=o[serve.HEAD_PAST],
        state=o[serve.STATE],
        prompt=o[serve.PROMPT],
    )
    port = server.rsplit(":", 1)[1]
    run = subprocess.run(
        [str(CLIENT_PYTHON), str(REPO / "tests" / "openpi_client_check.py"), port, "obs.npz", "out.npz"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=2 * TIMEOUT,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    assert json.loads(str(out["metadata"])) == json.loads(json.dumps(local.metadata))
    first, second = expected(local, [o, o])
    H = local.cfg.H
    for key in ("actions", "phase_plan", "phase_probs"):
        np.testing.assert_array_equal(out[f"infer_{key}"], first[key])
        np.testing.assert_array_equal(out[f"broker_{key}"][:H], first[key])  # step h = row h of one chunk
        np.testing.assert_array_equal(out[f"broker_{key}"][H], second[key][0])  # then a new chunk
    assert "Error in inference server" in str(out["error"]) and serve.HEAD in str(out["error"])


def _pack_raw(obj):
    return msgpack.packb(obj)


BAD = {
    "not msgpack": (lambda o: b"\xc1 this is not msgpack", "not a msgpack message"),
    "text frame": (lambda o: "hello", "text frame"),
    "not a map": (lambda o: serve.pack([1, 2, 3]), "map of observation keys"),
    "missing key": (lambda o: serve.pack({k: v for k, v in o.items() if k != serve.STATE}), serve.STATE),
    "image shape": (lambda o: serve.pack({**o, serve.HEAD: o[serve.HEAD][..., :2].copy()}), serve.HEAD),
    "image dtype": (lambda o: serve.pack({**o, serve.WRIST: o[serve.WRIST].astype(np.float32)}), serve.WRIST),
    "state shape": (lambda o: serve.pack({**o, serve.STATE: o[serve.STATE][:5].copy()}), serve.STATE),
    "NaN in state": (lambda o: serve.pack({**o, serve.STATE: np.full(8, np.nan, np.float32)}), "non-finite"),
    "prompt type": (lambda o: serve.pack({**o, serve.PROMPT: 7}), serve.PROMPT),
    "object dtype": (
        lambda o: _pack_raw({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}),
        "dtype object",
    ),
    "short buffer": (
        lambda o: _pack_raw({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [8]}),
        "needs 32 bytes",
    ),
    "oversized": (lambda o: serve.pack({**o, "padding": b"\0" * int(1.5 * LIMIT_MB * 2**20)}), "over the limit"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_request_gets_a_text_error_frame_and_the_server_keeps_serving(server, local, case):
    make, words = BAD[case]
    good = observation(4)
    bystander, _ = open_socket(server)  # connected before the bad client, served after it
    with bystander:
        bad, _ = open_socket(server)
        with bad:
            bad.send(make(good))
            reply = bad.recv(timeout=TIMEOUT)
            assert isinstance(reply, str) and reply.startswith("error: ") and words in reply, reply
            assert "\n" not in reply
            with pytest.raises(ConnectionClosed):
                bad.recv(timeout=TIMEOUT)
        bystander.send(serve.pack(good))
        assert_same_reply(serve.unpack(bystander.recv(timeout=TIMEOUT)), expected(local, [good])[0])


def test_a_message_over_twice_the_limit_is_not_read_and_the_server_keeps_serving(server, local):
    ws, _ = open_socket(server)
    with ws:
        ws.send(b"\0" * int(2.5 * LIMIT_MB * 2**20))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=TIMEOUT)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009  # message too big
    good = observation(5)
    ws, _ = open_socket(server)
    with ws:
        ws.send(serve.pack(good))
        assert_same_reply(serve.unpack(ws.recv(timeout=TIMEOUT)), expected(local, [good])[0])


def test_eight_concurrent_clients_each_get_their_own_answers(server, local):
    n, per_client = 8, 3
    requests = {c: [observation(100 + c * per_client + i) for i in range(per_client)] for c in range(n)}
    start, replies, errors = threading.Barrier(n, timeout=TIMEOUT), {}, []

    def client(c):
        try:
            ws, _ = open_socket(server)
            with ws:
                start.wait()
                replies[c] = []
                for o in requests[c]:
                    ws.send(serve.pack(o))
                    replies[c].append(serve.unpack(ws.recv(timeout=TIMEOUT)))
        except Exception as err:  # reported below
            errors.append(f"client {c}: {type(err).__name__}: {err}")

    threads = [threading.Thread(target=client, args=(c,)) for c in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(2 * TIMEOUT)
    assert not errors and len(replies) == n, errors
    for c in range(n):
        for got, want in zip(replies[c], expected(local, requests[c])):
            assert_same_reply(got, want)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signals_shut_the_server_down_cleanly(runs, tmp_path, sig):
    proc, url, lines = start_server(runs / "original" / "seed0", tmp_path=tmp_path)
    try:
        ws, meta = open_socket(url)
        assert meta["reply_keys"] == ["actions", "server_timing"]  # no planner: no plan in the reply
        with ws:
            ws.send(serve.pack(observation(6)))
            reply = serve.unpack(ws.recv(timeout=TIMEOUT))
            assert set(reply) == {"actions", "server_timing"}
            proc.send_signal(sig)
            assert proc.wait(TIMEOUT) == 0
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=TIMEOUT)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001  # going away
        assert lines.get(timeout=TIMEOUT).strip() == "stopped"
    finally:
        stop_server(proc)


def test_runs_that_cannot_be_served_are_refused_with_one_line(runs, tmp_path):
    with pytest.raises(serve.ServeError, match="ground-truth"):
        serve.ServedPolicy.load(runs / "oracle" / "seed0")
    with pytest.raises(serve.ServeError, match="no finished run"):
        serve.ServedPolicy.load(tmp_path / "nothing")
    hist = serve.ServedPolicy.load(runs / "histogram_film" / "seed0")
    reply = hist.infer(observation(7), hist.new_generator())
    H, K = hist.cfg.H, hist.cfg.n_phases
    assert set(reply) == {"actions", "phase_histogram", "server_timing"} and reply["phase_histogram"].shape == (H, K)
    np.testing.assert_allclose(reply["phase_histogram"].sum(-1), 1, rtol=1e-5)
    assert (reply["phase_histogram"] == reply["phase_histogram"][0]).all()
    code, err = cli("serve.py", "--run", str(runs / "oracle" / "seed0"), "--port", "0")
    assert code != 0 and err.strip().startswith("error: ") and "ground-truth" in err
    assert len(err.strip().splitlines()) == 1


def test_a_negative_noise_seed_is_refused_with_one_line(tmp_path):
    code, err = cli("serve.py", "--run", str(tmp_path / "nothing"), "--port", "0", "--seed", "-5")
    assert code == 1 and err.strip() == "error: --seed must be >= 0, got -5", err[-2000:]


def test_simulate_cli_runs_closed_loop_through_the_server(server, runs, tmp_path):
    """`simulate.py --policy ws://...`: the same outcomes as the in-process run at --num-envs 1 (batch 1,
    as the server answers), side by side."""
    local_run = str(runs / "phaseplan" / "seed0")
    argv = [
        "--policy",
        f"{local_run},{server}",
        "--episodes",
        "2",
        "--seed",
        "700",
        "--video",
        "none",
        "--num-envs",
        "1",
    ]
    out = simulate.main([*argv, "--out", str(tmp_path)])
    here, there = (out["episodes"][name] for name in (local_run, server))
    keys = ("success", "frames", "wrong_picks", "drops")
    for a, b in zip(here, there):
        assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
    argv = ["--policy", "ws://127.0.0.1:9", "--episodes", "1", "--out", str(tmp_path / "x")]
    code, err = cli("simulate.py", *argv, timeout=60)
    assert code == 1 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("error: cannot connect to ws://127.0.0.1:9")


def test_noise_scale_reaches_the_sampler_and_bad_scales_are_refused(runs, server, tmp_path):
    folder = runs / "phaseplan" / "seed0"
    obs = observation(3)
    answer = lambda policy, seed: policy.infer(obs, torch.Generator().manual_seed(seed))["actions"]  # noqa: E731
    still = serve.ServedPolicy.load(folder, noise_scale=0.0)
    np.testing.assert_array_equal(answer(still, 0), answer(still, 1))  # no noise: one answer
    paper = serve.ServedPolicy.load(folder, noise_scale=1.0)
    assert not np.allclose(answer(paper, 0), answer(paper, 1))
    half = serve.ServedPolicy.load(folder, noise_scale=0.5)
    for one, other in ((paper, still), (paper, half), (half, still)):
        assert not np.allclose(answer(one, 0), answer(other, 0))
    default = serve.ServedPolicy.load(folder)  # serve.NOISE_SCALE
    np.testing.assert_array_equal(
        answer(default, 0), answer(serve.ServedPolicy.load(folder, noise_scale=serve.NOISE_SCALE), 0)
    )
    for bad in (-0.5, float("nan"), float("inf"), "1"):
        with pytest.raises(serve.ServeError, match="--noise-scale"):
            serve.ServedPolicy.load(folder, noise_scale=bad)
    code, err = cli("serve.py", "--run", str(folder), "--port", "0", "--noise-scale", "-1")
    assert code == 1 and err.strip() == "error: --noise-scale must be a finite number >= 0, got -1.0"
    # simulate.py asked for another scale than the server samples with: refused, nothing written
    argv = ["--policy", server, "--noise-scale", "0.25", "--episodes", "1", "--video", "none"]
    code, err = cli("simulate.py", *argv, "--out", str(tmp_path / "x"), timeout=60)
    assert code == 1 and "Traceback" not in err, err[-2000:]
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: --noise-scale 0.25:") and f"noise scale {serve.NOISE_SCALE:g}" in line, line
    assert not (tmp_path / "x").exists()
