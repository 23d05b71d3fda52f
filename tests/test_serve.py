"""`foresight serve` against the real openpi client: proxy and monitor mode equal the in-process monitor.

One module fixture trains the real chain on the session's synthetic rollouts (the tiny AC predictor through
`foresight fit` with a state token, features through the extraction LightningModule, an LSTM
FailureDetectorModule fitted by a Trainer with ConformalCalibration), as tests/test_monitor.py does. The
policy server is written here, on openpi's protocol (openpi_client.msgpack_numpy, metadata first), and
replays the recorded chunks. Every socket is on 127.0.0.1; every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from openpi_client import msgpack_numpy
from openpi_client.runtime.agents.policy_agent import PolicyAgent
from openpi_client.runtime.environment import Environment
from openpi_client.runtime.runtime import Runtime
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect as ws_connect
from websockets.sync.server import serve as sync_serve

from foresight_pl.cli import main as cli_main
from foresight_pl.conformal.callback import ConformalCalibration, load_bands
from foresight_pl.data.shards import iter_episodes
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.errors import ConfigError, ServeError
from foresight_pl.features.extraction import FeatureExtractor
from foresight_pl.features.shards import write_feature_shards
from foresight_pl.monitor.failure_monitor import FailureMonitor
from foresight_pl.predictor.module import ACPredictorModule
from foresight_pl.serve import codec
from foresight_pl.serve.cli import _parser, build_server
from foresight_pl.serve.client import MonitorClient
from foresight_pl.serve.protocol import EPISODE_KEY, RESET_KEY, ServeOptions
from foresight_pl.serve.server import MonitorServer
from foresight_pl.serve.subscriber import MonitorSubscriber
from foresight_pl.trainer.cli import run_lightning_cli

ROOT = Path(__file__).resolve().parents[1]
SPLIT = {
    "train": ["ep00000", "ep00001", "ep00003"],
    "val": ["ep00002", "ep00004"],
    "calib": ["ep00005", "ep00000"],
    "test": ["ep00002", "ep00005"],
}
N = 12  # calls per replayed episode: enough for the window (8) to fill and slide
LIMIT = 64_000  # max_message_bytes of the servers here: a 64x64 uint8 frame message is ~12.6 kB

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.timeout(120)]


@pytest.fixture(scope="module")
def models(tiny_rollouts, tmp_path_factory, one_thread):
    """Predictor and detector checkpoints, the episodes, and a template monitor at alpha 0.5."""
    root = tmp_path_factory.mktemp("serve")
    run_lightning_cli([
        "fit", "--config", str(ROOT / "configs/predictor/tiny.yaml"), f"--data.shards={tiny_rollouts}",
        "--data.num_workers=0", "--data.init_args.use_state=true",
        "--model.init_args.backbone.init_args.use_state=true", "--model.init_args.backbone.init_args.state_dim=4",
        "--model.init_args.warmup_steps=0", "--trainer.max_steps=2", "--trainer.max_epochs=1",
        "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1", "--trainer.logger=false",
        f"--trainer.default_root_dir={root}", f"--trainer.callbacks.init_args.dirpath={root / 'ckpt'}",
    ])  # fmt: skip
    predictor = root / "ckpt" / "last.ckpt"
    backbone = ACPredictorModule.load_from_checkpoint(predictor, map_location="cpu").backbone.eval()
    extractor = FeatureExtractor(backbone, predictor_checkpoint=str(predictor))
    episodes = {ep.episode_id: ep for ep in iter_episodes(tiny_rollouts)}
    records = []
    for ep in episodes.values():
        batch = {"episode_id": ep.episode_id, "label": ep.label, "task": ep.task, "policy": ep.policy,
                 "exec_horizon": ep.exec_horizon, "failure_onset": ep.failure_onset, "frames": ep.frames,
                 "chunks": ep.chunks, "states": ep.states, "policy_features": None}  # fmt: skip
        records.append(extractor.predict_step(batch, 0))
    write_feature_shards(records, root / "features", backbone_info=extractor.backbone_info())
    module = FailureDetectorModule(head="lstm", head_kwargs={"hidden_dim": 32}, lr=1e-3)
    dm = FeatureDataModule(str(root / "features"), split_episodes=SPLIT, kind="predicted", batch_size=8)
    trainer = Trainer(
        max_epochs=2, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=root,
        callbacks=[ModelCheckpoint(dirpath=root / "det", filename="best", monitor="val/auroc", mode="max"),
                   ConformalCalibration(alphas=[0.1, 0.5], quantile="linear")],
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    detector = root / "det" / "best.ckpt"
    template = FailureMonitor.from_checkpoints(predictor, detector, alpha=0.5)
    return {"root": root, "predictor": predictor, "detector": detector, "episodes": episodes, "template": template}


def _episode(models, ep_id: str = "ep00002"):
    ep = models["episodes"][ep_id]
    return ep.frames[:N], ep.chunks[:N], ep.states[:N]


def _reference(models, ep_id: str = "ep00002", band=None) -> list:
    """The in-process FailureMonitor.step verdicts of the first N calls (a fresh stream, same models)."""
    t = models["template"]
    mon = FailureMonitor(t.backbone, t.head, t.band if band is None else band, score_smoothing=t.score_smoothing)
    frames, chunks, states = _episode(models, ep_id)
    return mon.run_episode(frames, chunks, states, episode_id=ep_id)


def _server(models, band=None, **options) -> MonitorServer:
    t = models["template"]
    template = t if band is None else FailureMonitor(t.backbone, t.head, band, score_smoothing=t.score_smoothing)
    opts = ServeOptions(port=0, max_message_bytes=LIMIT, **options)
    return MonitorServer(template, opts, alpha=0.5).start_in_thread()


@pytest.fixture(scope="module")
def monitor_server(models):
    server = _server(models)
    yield server
    server.stop()


def _raw(port: int):
    """A plain websocket client (to send bytes no client library would), metadata already read."""
    ws = ws_connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=10, proxy=None)
    assert isinstance(ws.recv(timeout=10), bytes)
    return ws


# -- the codec: openpi's layout, a strict reader ---------------------------------------------------------------


def test_codec_reads_and_writes_openpi_layout_byte_for_byte():
    obs = {"observation/image": np.arange(48, dtype=np.uint8).reshape(4, 4, 3), "observation/state": np.ones(4),
           "prompt": "pick", "n": np.float32(2.5), "nested": {"a": [1, 2.0, None, True]},
           "words": np.array(["pick", "up"]), "raw": np.array([b"ab"])}  # fmt: skip
    wire = msgpack_numpy.packb(obs)
    assert codec.packb(obs) == wire  # the same bytes as openpi's own encoder
    back = codec.unpackb(wire)
    np.testing.assert_array_equal(back["observation/image"], obs["observation/image"])
    assert back["observation/image"].dtype == np.uint8 and back["observation/state"].dtype == np.float64
    assert back["n"] == np.float32(2.5) and type(back["n"]) is np.float32
    assert back["prompt"] == "pick" and back["nested"] == {"a": [1, 2.0, None, True]}
    assert back["words"].tolist() == ["pick", "up"] and back["raw"].tolist() == [b"ab"]  # fixed-width text
    np.testing.assert_array_equal(msgpack_numpy.unpackb(codec.packb(back))["observation/state"], np.ones(4))


@pytest.mark.parametrize(
    "payload, match",
    [
        (msgpack.packb({"x": msgpack.ExtType(42, b"\x80\x04")}), "ext type 42"),
        (msgpack.packb(msgpack.Timestamp(1, 0)), "Timestamp is not allowed"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}), "'|O'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 16, b"dtype": "<c8", b"shape": [2]}), "'<c8'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": ">f4", b"shape": [2]}), "'>f4'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "<M8[s]", b"shape": [1]}), "'<M8"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "[('a', '<f4')]", b"shape": [0]}), "'a'"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 7, b"dtype": "<f4", b"shape": [2]}), "needs 8"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "non-negative"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [0], b"x": 1}), "exactly"),
        (msgpack.packb({b"__npgeneric__": True, b"data": "os.system", b"dtype": "<f4"}), "must be a number"),
        (msgpack.packb({1: 2}), "map keys must be strings"),
        (b"\xc1garbage", "not a msgpack message"),
        (msgpack.packb([1]) + b"\x01", "not a msgpack message"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_codec_refuses_everything_outside_the_allow_list(payload, match):
    """Each payload is refused with an error naming what was found (ids: the expected message)."""
    with pytest.raises(codec.CodecError, match=match):
        codec.unpackb(payload)


def test_codec_size_limit_and_unsendable_values():
    with pytest.raises(codec.CodecError, match="over the limit of 10 bytes"):
        codec.unpackb(codec.packb({"x": np.zeros(8)}), max_bytes=10)
    with pytest.raises(codec.CodecError, match="dtype object"):
        codec.packb({"x": np.array([object()])})
    with pytest.raises(codec.CodecError, match="type set"):
        codec.packb({"x": {1, 2}})


# -- monitor mode ----------------------------------------------------------------------------------------------


def test_monitor_mode_scores_equal_in_process_step_and_metadata(models, monitor_server):
    ref = _reference(models)
    frames, chunks, states = _episode(models)
    with MonitorClient(port=monitor_server.port) as client:
        meta = client.metadata
        assert meta["mode"] == "monitor" and meta["alpha"] == 0.5 and meta["feature_kind"] == "predicted"
        assert (meta["chunk_len"], meta["action_dim"], meta["state_dim"]) == (8, 4, 4)
        assert meta["calibrated_horizon"] == models["template"].band.horizon
        assert client.reset("ep00002") == {"type": "reset", "episode_id": "ep00002", "t": 0}
        got = [client.step(frames[i], chunks[i], states[i]) for i in range(N)]
    np.testing.assert_allclose([g["score"] for g in got], [s.score for s in ref], atol=1e-6, rtol=0)
    assert [g["t"] for g in got] == list(range(N))
    assert [g["delta"] for g in got] == [s.threshold for s in ref]
    assert [(g["alarm"], g["crossed"], g["first_alarm_call"]) for g in got] == [
        (s.alarm, s.crossed, s.first_alarm_call) for s in ref
    ]
    assert all(g["latency_ms"] > 0 for g in got)


def test_every_bad_message_gets_one_error_reply_and_the_episode_continues(models, monitor_server):
    ref = _reference(models)
    frames, chunks, states = _episode(models)
    bad_chunk = chunks[3].copy()
    bad_chunk[2, 1] = np.nan

    def step(**over):
        return {"type": "step", "frame": frames[3], "chunk": chunks[3], "state": states[3], **over}

    bad = {  # message -> what its error reply must say
        "wrong dtype": (codec.packb(step(frame=frames[3].astype(np.float32))), "uint8 frame"),
        "wrong frame size": (codec.packb(step(frame=np.zeros((32, 32, 3), np.uint8))), "found (32, 32)"),
        "channels first": (codec.packb(step(frame=np.ascontiguousarray(frames[3].transpose(2, 0, 1)))), "(H, W, 3)"),
        "chunk width": (codec.packb(step(chunk=np.zeros((8, 7), np.float32))), "found (8, 7)"),
        "NaN": (codec.packb(step(chunk=bad_chunk)), "non-finite value nan at index (2, 1)"),
        "missing key": (codec.packb({"type": "step", "frame": frames[3]}), "missing key(s) ['chunk']"),
        "missing state": (codec.packb(step(state=None)), "no state was given"),
        "no type": (codec.packb({"frame": frames[3]}), "type 'reset' or 'step'"),
        "oversized": (codec.packb(step(pad=np.zeros(LIMIT, np.uint8))), f"over the limit of {LIMIT} bytes"),
        "ext type": (msgpack.packb({"type": "step", "frame": msgpack.ExtType(1, b"x")}), "ext type 1"),
        "object dtype": (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}), "|O"),
        "garbage": (os.urandom(7) + b"\xc1", "not a msgpack message"),
        "not a map": (codec.packb([1, 2]), "expected a msgpack map"),
        "text frame": ("hello", "found a text frame"),
    }
    ws = _raw(monitor_server.port)
    ws.send(codec.packb({"type": "reset", "episode_id": "ep00002"}))
    codec.unpackb(ws.recv(timeout=10))
    got = []
    for i in range(N):
        if i == 3:  # every bad message in the middle of the episode, each answered with one error text
            for name, (message, match) in bad.items():
                ws.send(message)
                reply = ws.recv(timeout=10)
                assert isinstance(reply, str) and match in reply, (name, reply)
                assert reply.startswith("foresight serve: ") and "\n" not in reply
        ws.send(codec.packb({"type": "step", "frame": frames[i], "chunk": chunks[i], "state": states[i]}))
        got.append(codec.unpackb(ws.recv(timeout=10)))
    ws.close()
    # The stream never saw the bad messages: the same scores as a clean run.
    np.testing.assert_allclose([g["score"] for g in got], [s.score for s in ref], atol=1e-6, rtol=0)
    assert [g["t"] for g in got] == list(range(N))


def test_a_message_past_the_hard_limit_closes_only_its_connection(models, monitor_server):
    frames, chunks, states = _episode(models)
    with MonitorClient(port=monitor_server.port) as other:
        other.reset("b")
        first = other.step(frames[0], chunks[0], states[0])
        ws = _raw(monitor_server.port)
        ws.send(codec.packb({"pad": np.zeros(4 * LIMIT + 1, np.uint8)}))  # beyond 4 x the limit: not even read
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1009  # "message too big"
        assert other.step(frames[1], chunks[1], states[1])["t"] == first["t"] + 1  # the other stream is untouched


def test_disconnect_mid_episode_and_two_clients_at_once(models, monitor_server):
    refs = {e: _reference(models, e) for e in ("ep00002", "ep00005")}
    a = MonitorClient(port=monitor_server.port)
    frames, chunks, states = _episode(models, "ep00002")
    a.reset("ep00002")
    for i in range(5):
        a.step(frames[i], chunks[i], states[i])
    a._ws.socket.close()  # drop the TCP connection without a closing handshake, mid-episode
    results: dict[str, list] = {}

    def run(ep_id: str) -> None:
        f, c, s = _episode(models, ep_id)
        with MonitorClient(port=monitor_server.port) as client:
            client.reset(ep_id)
            results[ep_id] = [client.step(f[i], c[i], s[i])["score"] for i in range(N)]

    threads = [threading.Thread(target=run, args=(e,)) for e in refs]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    for ep_id, ref in refs.items():  # interleaved on one server, each stream equal to its own in-process run
        np.testing.assert_allclose(results[ep_id], [s.score for s in ref], atol=1e-6, rtol=0)
    deadline = time.monotonic() + 10
    while monitor_server.connections and time.monotonic() < deadline:
        time.sleep(0.05)
    assert monitor_server.connections == 0  # the dropped connection's stream is gone too


def test_healthz_api_key_and_bind_address(models):
    server = _server(models, api_key="s3cret")
    try:
        body = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10).read()
        assert body == b"ok monitor 0\n"
        with pytest.raises(ServeError, match="401"):
            MonitorClient(port=server.port, timeout=10)
        with pytest.raises(ServeError, match="401"):
            MonitorClient(port=server.port, api_key="wrong", timeout=10)
        with MonitorClient(port=server.port, api_key="s3cret") as client:
            assert client.metadata["mode"] == "monitor"
    finally:
        server.stop()
    assert ServeOptions().host == "127.0.0.1"  # loopback unless told otherwise
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5)  # stopped: nothing listens


# -- proxy mode: the real openpi client through the proxy ------------------------------------------------------


class PolicyServer:
    """An openpi-protocol policy server: metadata first, then {"actions": chunk} for obs["step"] (recorded)."""

    def __init__(self, chunks: np.ndarray, api_key: str | None = None) -> None:
        self.chunks = chunks
        self.calls = 0

        def check_key(connection, request):
            if api_key is not None and request.headers.get("Authorization") != f"Api-Key {api_key}":
                return connection.respond(401, "wrong key\n")
            return None

        def handler(ws) -> None:
            ws.send(msgpack_numpy.packb({"policy": "replay", "action_horizon": int(chunks.shape[1])}))
            try:
                for raw in ws:
                    obs = msgpack_numpy.unpackb(raw)
                    assert RESET_KEY not in obs and EPISODE_KEY not in obs  # the proxy's keys never reach it
                    time.sleep(float(obs.get("sleep", 0.0)))
                    self.calls += 1
                    t = int(obs["step"])
                    ws.send(msgpack_numpy.packb({"actions": self.chunks[t], "server_timing": {"infer_ms": 0.1}}))
            except ConnectionClosed:
                pass

        self.server = sync_serve(handler, "127.0.0.1", 0, compression=None, max_size=None, process_request=check_key)
        self.port = self.server.socket.getsockname()[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.server.shutdown()
        self.thread.join(10)


@pytest.fixture
def policy(models):
    server = PolicyServer(models["episodes"]["ep00002"].chunks[:N])
    yield server
    server.stop()


def _obs(models, i: int, ep_id: str = "ep00002", **extra) -> dict:
    frames, _, states = _episode(models, ep_id)
    return {"observation/image": frames[i], "observation/state": states[i], "prompt": "pick", "step": i, **extra}


def test_openpi_client_through_the_proxy_equals_in_process_monitor(models, policy):
    ref = _reference(models)
    proxy = _server(models, policy=f"127.0.0.1:{policy.port}", state_key="observation/state")
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        meta = client.get_server_metadata()
        assert meta["policy"] == "replay" and meta["action_horizon"] == 8  # the policy server's own metadata
        assert meta["foresight"]["mode"] == "proxy" and meta["foresight"]["state_key"] == "observation/state"
        other = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)  # a second robot at the same time
        others: list = []
        thread = threading.Thread(target=lambda: others.extend(other.infer(_obs(models, i)) for i in range(N)))
        thread.start()
        replies = [client.infer(_obs(models, i)) for i in range(N)]
        thread.join(60)
    finally:
        proxy.stop()
    chunks = models["episodes"]["ep00002"].chunks
    for i, r in enumerate(replies):  # the policy's reply, unchanged, plus the verdict
        np.testing.assert_array_equal(r["actions"], chunks[i])
        assert r["actions"].dtype == chunks.dtype and r["server_timing"] == {"infer_ms": 0.1}
    for got in (replies, others):  # each connection its own stream, equal to the in-process monitor
        scores = [r["foresight"]["score"] for r in got]
        np.testing.assert_allclose(scores, [s.score for s in ref], atol=1e-6, rtol=0)
        assert [r["foresight"]["alarm"] for r in got] == [s.alarm for s in ref]
        assert [r["foresight"]["t"] for r in got] == list(range(N))
    assert policy.calls == 2 * N


def test_proxy_on_alarm_stop_withholds_actions_until_a_reset(models, policy):
    ref = _reference(models)
    t0 = 6
    delta = np.array([s.score for s in ref]) + 1e-3
    delta[t0] -= 2e-3  # the first crossing at call 6
    proxy = _server(models, band=delta, policy=f"127.0.0.1:{policy.port}", state_key="observation/state",
                    on_alarm="stop")  # fmt: skip
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        for i in range(t0):
            assert client.infer(_obs(models, i))["foresight"]["alarm"] is False
        with pytest.raises(RuntimeError, match=r"alarm at call 6 .* the policy's actions are withheld"):
            client.infer(_obs(models, t0))
        calls = policy.calls
        with pytest.raises(RuntimeError, match=r"raised at call 6 .* not forwarded"):
            client.infer(_obs(models, t0 + 1))
        assert policy.calls == calls  # nothing reached the policy after the alarm
        reset = client.infer({RESET_KEY: True, EPISODE_KEY: "again"})
        assert reset == {"foresight": {"reset": True, "episode_id": "again", "t": 0}}
        first = client.infer(_obs(models, 0))
        assert first["foresight"]["t"] == 0 and first["foresight"]["alarm"] is False
        np.testing.assert_allclose(first["foresight"]["score"], ref[0].score, atol=1e-6)
    finally:
        proxy.stop()


def test_proxy_annotate_passes_the_policy_reply_when_the_monitor_cannot_judge(models, policy):
    proxy = _server(models, policy=f"127.0.0.1:{policy.port}", state_key="observation/state")
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        obs = _obs(models, 0)
        del obs["observation/image"]
        reply = client.infer(obs)  # fail-open: the robot still gets its actions, the verdict says why not scored
        np.testing.assert_array_equal(reply["actions"], policy.chunks[0])
        assert "no key 'observation/image'" in reply["foresight"]["error"] and reply["foresight"]["t"] == 0
        reply = client.infer(_obs(models, 0, **{"observation/image": np.zeros((64, 64, 3), np.float32)}))
        assert "uint8 frame" in reply["foresight"]["error"]
        calls = policy.calls
        client._ws.send(msgpack.packb({"x": msgpack.ExtType(3, b"")}))  # what openpi's packer would never send
        response = client._ws.recv(timeout=10)
        assert isinstance(response, str) and "ext type 3" in response and policy.calls == calls  # not forwarded
        assert client.infer(_obs(models, 0))["foresight"]["t"] == 0  # the stream is as it was
    finally:
        proxy.stop()


def test_proxy_policy_timeout_and_unreachable_policy(models, policy):
    proxy = _server(models, policy=f"127.0.0.1:{policy.port}", state_key="observation/state", policy_timeout_s=1.0)
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        start = time.monotonic()
        with pytest.raises(RuntimeError, match=r"did not answer within 1\.0 s"):
            client.infer(_obs(models, 0, sleep=3.0))
        assert time.monotonic() - start < 2.5  # the error comes at the timeout, not when the policy answers
        assert client.infer(_obs(models, 0))["foresight"]["t"] == 0  # reconnected; the stream unchanged
    finally:
        proxy.stop()
    dead = _server(models, policy="127.0.0.1:1", policy_timeout_s=2.0)  # nothing listens on port 1
    try:
        ws = ws_connect(f"ws://127.0.0.1:{dead.port}", open_timeout=10, proxy=None)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1011 and "cannot reach the policy server" in closed.value.rcvd.reason
    finally:
        dead.stop()


def test_proxy_api_keys_on_both_sides(models):
    policy = PolicyServer(models["episodes"]["ep00002"].chunks[:N], api_key="policy-key")
    good = _server(models, policy=f"127.0.0.1:{policy.port}", state_key="observation/state", api_key="robot-key",
                   policy_api_key="policy-key")  # fmt: skip
    bad = _server(models, policy=f"127.0.0.1:{policy.port}", policy_api_key="wrong")
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=good.port, api_key="robot-key")
        assert client.infer(_obs(models, 0))["foresight"]["t"] == 0
        with pytest.raises(InvalidStatus, match="401"):  # openpi's client without the proxy's key
            WebsocketClientPolicy(host="127.0.0.1", port=good.port)
        ws = ws_connect(f"ws://127.0.0.1:{bad.port}", open_timeout=10, proxy=None)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1011 and "refused the connection" in closed.value.rcvd.reason
    finally:
        good.stop()
        bad.stop()
        policy.stop()


# -- the openpi Runtime subscriber -----------------------------------------------------------------------------


class ReplayEnvironment(Environment):
    """An openpi runtime Environment that shows the recorded frames and states, one call per step."""

    def __init__(self, frames, states, steps: int) -> None:
        self.frames, self.states, self.steps = frames, states, steps
        self.t = 0
        self.applied: list[np.ndarray] = []

    def reset(self) -> None:
        self.t = 0

    def is_episode_complete(self) -> bool:
        return self.t >= self.steps

    def get_observation(self) -> dict:
        return {"observation/image": self.frames[self.t], "observation/state": self.states[self.t], "step": self.t}

    def apply_action(self, action: dict) -> None:
        self.applied.append(action["actions"])
        self.t += 1


def test_runtime_subscriber_sends_every_step_and_can_stop_the_episode(models, monitor_server, policy):
    ref = _reference(models)
    frames, _, states = _episode(models)
    env = ReplayEnvironment(frames, states, N)
    agent = PolicyAgent(WebsocketClientPolicy(host="127.0.0.1", port=policy.port))  # the policy, unchanged
    with MonitorClient(port=monitor_server.port) as client:
        sub = MonitorSubscriber(client, state_key="observation/state")
        Runtime(env, agent, [sub], num_episodes=1).run()
        np.testing.assert_allclose([v["score"] for v in sub.verdicts], [s.score for s in ref], atol=1e-6, rtol=0)
        assert len(env.applied) == N and sub.episodes == 1
    # An alarm can end the episode: a band first crossed at call 4, on_alarm -> Runtime.mark_episode_complete.
    delta = np.array([s.score for s in ref]) + 1e-3
    delta[4] -= 2e-3
    server = _server(models, band=delta)
    try:
        env = ReplayEnvironment(frames, states, N)
        with MonitorClient(port=server.port) as client:
            holder: dict = {}
            sub = MonitorSubscriber(client, state_key="observation/state",
                                    on_alarm=lambda v: holder["runtime"].mark_episode_complete())  # fmt: skip
            holder["runtime"] = Runtime(env, agent, [sub], num_episodes=1)
            holder["runtime"].run()
        assert len(env.applied) == 5 and sub.alarm and sub.verdicts[-1]["first_alarm_call"] == 4
    finally:
        server.stop()


def test_subscriber_collects_single_actions_into_chunks(models, monitor_server):
    ref = _reference(models)
    frames, chunks, states = _episode(models)
    with MonitorClient(port=monitor_server.port) as client:
        sub = MonitorSubscriber(client, state_key="observation/state")
        sub.on_episode_start()
        for i in range(3):  # an ActionChunkBroker's steps: one action each, the frame of the chunk's first
            for j in range(8):
                obs = {"observation/image": frames[i] if j == 0 else frames[i + 1], "observation/state": states[i]}
                if j:
                    obs["observation/state"] = states[i + 1]
                sub.on_step(obs, {"actions": chunks[i][j]})
        sub.on_step({"observation/image": frames[3], "observation/state": states[3]}, {"actions": chunks[3][0]})
        sub.on_episode_end()
    np.testing.assert_allclose([v["score"] for v in sub.verdicts], [s.score for s in ref[:3]], atol=1e-6, rtol=0)
    assert sub.unscored_steps == 1  # the incomplete last chunk is counted, never padded


# -- the CLI ---------------------------------------------------------------------------------------------------


def test_build_server_from_a_deploy_directory_and_bad_flags(models, tmp_path):
    bands = tmp_path / "bands.json"
    bands.write_text(json.dumps(load_bands(models["detector"]).payload))
    (tmp_path / "deploy.json").write_text(json.dumps({"members": [str(models["detector"])], "bands": str(bands)}))
    args = _parser().parse_args(["--deploy", str(tmp_path), "--predictor", str(models["predictor"]), "--alpha", "0.5"])
    server = build_server(args)
    meta = server.meta
    assert set(meta["models"]) == {"predictor", "detector0", "bands"} and meta["alpha"] == 0.5
    assert all(len(m["sha256_16"]) == 16 for m in meta["models"].values())
    assert np.array_equal(server.template.delta, models["template"].delta)
    for argv, match in [
        (["--predictor", "p"], "one of --deploy DIR or --detector"),
        (["--deploy", str(tmp_path / "none"), "--predictor", "p"], "cannot read"),
        (["--detector", "d"], "expected --predictor"),
        (["--detector", "d", "--predictor", "p", "--alpha", "1.5"], "strictly between 0 and 1"),
        (["--detector", "d", "--predictor", "p", "--policy", "nohostport"], "HOST:PORT"),
    ]:
        with pytest.raises(ConfigError, match=match):
            build_server(_parser().parse_args(argv))


def test_cli_serves_until_ctrl_c_and_closes_connections_cleanly(models, capsys):
    """`foresight serve` in this process (the models load in a second), stopped by a real SIGINT."""
    with socket.socket() as sock:  # a free port on loopback for the server to take
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    argv = ["serve", "--predictor", str(models["predictor"]), "--detector", str(models["detector"]), "--alpha",
            "0.5", "--port", str(port)]  # fmt: skip
    seen: dict = {}

    def robot() -> None:
        frames, chunks, states = _episode(models)
        deadline = time.monotonic() + 30
        while True:
            try:
                client = MonitorClient(port=port, timeout=10)
                break
            except ServeError:
                if time.monotonic() > deadline:
                    os.kill(os.getpid(), signal.SIGINT)
                    return
                time.sleep(0.1)
        client.reset("x")
        seen["score"] = client.step(frames[0], chunks[0], states[0])["score"]
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C
        try:
            client._receive()
        except ServeError as err:
            seen["closed"] = str(err)

    thread = threading.Thread(target=robot, daemon=True)
    thread.start()
    assert cli_main(argv) == 0  # the SIGINT ends the server, not the process
    thread.join(30)
    out = capsys.readouterr().out
    assert f"monitor mode on ws://127.0.0.1:{port}" in out and "stopped after 1 connection(s)" in out
    np.testing.assert_allclose(seen["score"], _reference(models)[0].score, atol=1e-6)
    assert "1001" in seen["closed"]  # closed by the server with "going away"
    assert cli_main(["serve", "--predictor", "p"]) == 2  # a bad flag: one line, exit code 2
    err = capsys.readouterr().err
    assert err.startswith("foresight: error: foresight serve: expected one of") and err.count("\n") == 1
