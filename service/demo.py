"""``vprloc demo``: the whole product on a route it draws itself, in one command.

1. draw a synthetic route (two traversals, the second at dusk with shifts, blur and noise);
2. create the map ``demo`` from the first traversal and train its techniques (skipped when a ready
   ``demo`` map of the same route already exists);
3. start the server (gRPC + HTTP) and a robot key;
4. stream the second traversal through gRPC as a robot would, printing live progress;
5. print the final accuracy, then keep serving (or exit with ``--once``).
"""
from __future__ import annotations

import asyncio
import signal

import cv2

from .config import Settings

MAP = "demo"


def _route_images(places: int, seed: int):
    from .vpr.datasets import synthetic_route

    refs, queries = synthetic_route(places, seed=seed)
    enc = lambda im, ext: cv2.imencode(ext, im)[1].tobytes()  # noqa: E731
    return ([(f"place-{i:05d}.png", enc(im, ".png")) for i, im in enumerate(refs)],
            [enc(im, ".jpg") for im in queries])


def _ensure_map(store, places: int, seed: int, techniques, say) -> None:
    from .store import MapNotFound

    try:
        for info in reversed(store.versions(MAP)):
            if info.status == "ready" and info.n_places == places and info.description == f"synthetic seed {seed}":
                say(f"map '{MAP}' v{info.version} already trained, reusing it")
                return
    except MapNotFound:
        pass
    references, _ = _route_images(places, seed)
    info = store.create_version(MAP, references, description=f"synthetic seed {seed}")
    say(f"map '{MAP}' v{info.version}: {info.n_places} reference places stored")
    store.train_version(MAP, info.version, techniques=techniques, seed=seed,
                        progress=lambda frac, stage, msg: say(f"training {stage}: {msg}", frac))
    say(f"map '{MAP}' v{info.version} trained: {', '.join(techniques)}")


def run_demo(settings: Settings, places: int = 200, once: bool = False, seed: int = 0,
             say=lambda message, fraction=None: print(message)) -> int:
    return asyncio.run(_demo(settings, places, once, seed, say))


async def _demo(settings: Settings, places: int, once: bool, seed: int, say) -> int:
    from .app import ServiceContext
    from .client import LocalizationClient

    if places < 30:
        raise ValueError("the demo needs at least 30 places")
    ctx = ServiceContext(settings)
    techniques = tuple(settings.default_techniques)
    loop = asyncio.get_running_loop()
    await loop.run_in_executor(None, _ensure_map, ctx.store, places, seed, techniques, say)
    key, _ = ctx.keys.create("robot", "demo robot")
    await ctx.start()
    target = f"{settings.host}:{ctx.grpc_port}"
    say(f"server up: gRPC {target}, HTTP http://{settings.host}:{ctx.http_port}")
    _, queries = _route_images(places, seed)

    say(f"robot: streaming {len(queries)} frames over gRPC (the first answer waits for the techniques to load)")

    def robot() -> float:
        correct = 0
        with LocalizationClient(target, key) as client:
            with client.session("demo-robot", MAP, reset=True) as session:
                for i, frame in enumerate(queries):
                    answer = session.localize(frame)
                    ok = "error" not in answer and abs(answer["place_index"] - i) <= 1
                    correct += ok
                    if (i + 1) % 20 == 0 or i + 1 == len(queries):
                        say(f"robot frame {i + 1}/{len(queries)}: place {answer.get('place_index')} "
                            f"via {answer.get('technique')} [{'+'.join(answer.get('active', []))}] "
                            f"{answer.get('latency_ms', 0):.1f} ms, R@1 so far {correct / (i + 1):.3f}")
        return correct / len(queries)

    try:
        r1 = await loop.run_in_executor(None, robot)
        print(f"demo: robot localized {len(queries)} frames over gRPC, R@1 (+-1 place) = {r1:.3f}", flush=True)
        if not once:
            print(f"demo: serving on; robot key (shown once): {key}\n"
                  f"      try: vprloc localize --map {MAP} --query <folder> --grpc {target} --key <key>\n"
                  f"      Ctrl-C to stop", flush=True)
            stop = asyncio.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            await stop.wait()
    finally:
        await ctx.stop()
    return 0
