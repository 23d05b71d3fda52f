"""`foresight serve`: run the FailureMonitor beside a live policy over openpi's websocket protocol."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jsonargparse import ArgumentParser, Namespace

from foresight_pl.errors import ConfigError

DTYPES = ("float32", "float64", "bfloat16", "float16")
API_KEY_ENV = "FORESIGHT_SERVE_API_KEY"  # the key from the environment keeps it out of `ps`


def _parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="foresight serve",
        description="Serve the FailureMonitor on a websocket (openpi's msgpack protocol): monitor mode (the robot "
        "loop sends reset / step and reads the verdict) or proxy mode (--policy: between an openpi client and "
        "its policy server, adding a 'foresight' entry to each reply). docs/serve.md.",
    )
    p.add_argument("--deploy", help="a `foresight deploy` output directory (its deploy.json: members and bands)")
    p.add_argument("--predictor", help="AC predictor checkpoint (`foresight fit`); also with --deploy")
    p.add_argument("--detector", nargs="+", help="detector checkpoint(s), instead of --deploy (several need --bands)")
    p.add_argument("--bands", help="bands.json to use instead of the bands in the detector checkpoint")
    p.add_argument("--alpha", type=float, default=0.1, help="significance level of the band (default 0.1)")
    p.add_argument("--backbone-config", help="predictor YAML config, for a checkpoint that does not record it")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="port for the websocket and GET /healthz (default 8000)")
    p.add_argument("--policy", help="proxy mode: the openpi policy server, HOST:PORT or ws://HOST:PORT")
    p.add_argument("--policy-timeout", type=float, default=10.0, help="seconds to wait for the policy (default 10)")
    p.add_argument("--policy-api-key", help="API key the policy server requires (openpi's Api-Key header)")
    p.add_argument("--api-key", help=f"require this API key from clients (default: ${API_KEY_ENV}, else none)")
    p.add_argument("--frame-key", default="observation/image", help="observation key of the uint8 (H, W, 3) frame")
    p.add_argument("--actions-key", default="actions", help="policy reply key of the action chunk")
    p.add_argument("--state-key", help="observation key of the proprioceptive state (default: none)")
    p.add_argument("--image-size", type=int, nargs=2, help="expected frame H W (default: an episode's first frame)")
    p.add_argument("--on-alarm", default="annotate", choices=("annotate", "stop"), help="proxy mode (docs/serve.md)")
    p.add_argument("--on-nonfinite", default="raise", choices=("raise", "alarm"), help="a NaN score (docs/monitor.md)")
    p.add_argument("--max-message-mb", type=float, default=16.0, help="larger messages get an error reply (16)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--dtype", default="float32", choices=DTYPES, help="model dtype (default float32)")
    p.add_argument("--threads", type=int, help="torch CPU threads (beside a policy on the same CPU: its own cores)")
    return p


def _detectors(args: Namespace) -> tuple[list[str], str | None]:
    """The detector checkpoint(s) and bands file from --deploy or --detector/--bands."""
    if (args.deploy is None) == (args.detector is None):
        raise ConfigError("foresight serve: expected one of --deploy DIR or --detector CKPT [CKPT ...]")
    if args.detector is not None:
        return list(args.detector), args.bands
    path = Path(args.deploy) / "deploy.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"foresight serve --deploy: cannot read {path} (`foresight deploy` output): {err}") from None
    if not isinstance(summary.get("members"), list) or not summary.get("bands"):
        raise ConfigError(f"foresight serve --deploy: {path} names no members and bands; found keys {sorted(summary)}")
    return [str(m) for m in summary["members"]], args.bands or str(summary["bands"])


def build_server(args: Namespace) -> Any:
    """Load the models and return the MonitorServer the flags describe (not started)."""
    if args.predictor is None:
        raise ConfigError("foresight serve: expected --predictor CKPT (the world model; a deploy directory holds "
                          "only the detector members and the band)")  # fmt: skip
    if not 0.0 < args.alpha < 1.0 or math.isnan(args.alpha):
        raise ConfigError(f"foresight serve --alpha: expected a level strictly between 0 and 1, found {args.alpha}")
    if not args.max_message_mb > 0:
        raise ConfigError(f"foresight serve --max-message-mb: expected a positive size, found {args.max_message_mb}")
    from foresight_pl.serve.protocol import ServeOptions, policy_uri

    if args.policy is not None:
        policy_uri(args.policy)  # a malformed HOST:PORT fails before the models load
    options = ServeOptions(
        host=args.host,
        port=args.port,
        policy=args.policy,
        policy_timeout_s=args.policy_timeout,
        policy_api_key=args.policy_api_key,
        api_key=args.api_key or os.environ.get(API_KEY_ENV) or None,
        frame_key=args.frame_key,
        actions_key=args.actions_key,
        state_key=args.state_key,
        on_alarm=args.on_alarm,
        max_message_bytes=int(args.max_message_mb * (1 << 20)),
    )
    detectors, bands = _detectors(args)
    import torch

    from foresight_pl.features.shards import checkpoint_hash
    from foresight_pl.monitor.failure_monitor import FailureMonitor
    from foresight_pl.serve.server import MonitorServer

    if args.threads is not None:
        if args.threads < 1:
            raise ConfigError(f"foresight serve --threads: expected a positive number, found {args.threads}")
        torch.set_num_threads(args.threads)
    monitor = FailureMonitor.from_checkpoints(
        args.predictor,
        detectors[0] if len(detectors) == 1 else detectors,
        alpha=args.alpha,
        backbone=args.backbone_config,
        bands=bands,
        device=args.device,
        dtype=getattr(torch, args.dtype),
        frame_size=None if args.image_size is None else tuple(args.image_size),
        on_nonfinite=args.on_nonfinite,
    )
    files = {"predictor": args.predictor, **{f"detector{i}": d for i, d in enumerate(detectors)}}
    if bands is not None:
        files["bands"] = bands
    models = {name: {"path": str(p), "sha256_16": checkpoint_hash(p)} for name, p in files.items()}
    return MonitorServer(monitor, options, models=models, alpha=args.alpha)


async def _serve(server: Any) -> None:
    loop = asyncio.get_running_loop()
    stop = loop.create_future()
    for sig in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C: close every connection (1001), then exit 0
        loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
    task = asyncio.ensure_future(server.run(stop))
    while server.port is None and not task.done():
        await asyncio.sleep(0.01)
    if not task.done():
        o = server.options
        where = f"ws://{o.host}:{server.port}"
        extra = f", proxying {o.policy} (on_alarm: {o.on_alarm})" if o.policy else ""
        print(f"foresight serve: {o.mode} mode on {where} (GET /healthz){extra}; Ctrl-C stops", flush=True)
    await task
    print(f"foresight serve: stopped after {server.served} connection(s)", flush=True)


def main(argv: Sequence[str] = ()) -> int:
    """`foresight serve ...`: load the monitor, serve until Ctrl-C / SIGTERM."""
    args = _parser().parse_args(list(argv))
    try:
        import msgpack  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"foresight serve needs pip install 'foresight-pl[serve]' ({err})") from None
    server = build_server(args)
    try:
        asyncio.run(_serve(server))
    except OSError as err:  # the port is taken, the address is not this machine's ...
        raise ConfigError(f"foresight serve: cannot listen on {args.host}:{args.port}: {err}") from None
    return 0
