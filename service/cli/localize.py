"""``vprloc localize``: stream a folder of frames (or a recording) over gRPC as a robot would.

Each answer is printed throttled; at the end the share of frames answered, the last place and, where
the frames carry poses or a ground truth is given, the position error or R@1. ``--json`` keeps every
answer, ``--mcap`` writes the run with Foxglove's schemas.
"""
from __future__ import annotations

import time
from contextlib import nullcontext

from . import recordings as rec
from .failures import CLIError
from .output import Reporter, metres, write_json
from .parsing import non_negative_int
from .remote import grpc_client
from .settings import CLIENT, THROUGH_API, flags, settings_from, techniques_from


def register(sub) -> None:
    lo = sub.add_parser("localize", help="stream a folder of frames over gRPC as a robot would")
    lo.add_argument("--map", required=True)
    lo.add_argument("--query", required=True, help="folder of frames (filename order), or a recording (with "
                                                    "--image-topic)")
    lo.add_argument("--json", metavar="OUT", help="write the per-frame answers (each with the matched place's "
                                                  "'pose')")
    rec.flags(lo, "the recording", poses_csv=False)
    lo.add_argument("--rate", choices=["recorded", "fast"], default="recorded",
                    help="a recording's frames at the rate they were recorded (default), or each as soon as the "
                         "previous one is answered")
    lo.add_argument("--mcap", metavar="RUN", help="write the run as MCAP with Foxglove's schemas (query images, "
                                                  "matched poses, estimated position, answers)")
    lo.add_argument("--robot-id", default="cli-robot")
    lo.add_argument("--techniques", help="comma-separated subset of the map's techniques")
    lo.add_argument("--method", choices=["a_music", "music", "single"])
    lo.add_argument("--budget-ms", type=float, help="A-MuSIC latency budget per frame")
    lo.add_argument("--resume", action="store_true", help="continue the robot's previous sequence")
    lgt = lo.add_mutually_exclusive_group()
    lgt.add_argument("--tolerance", type=non_negative_int, help="print R@1 against aligned ground truth")
    lgt.add_argument("--ground-truth", help="print R@1 against a ground-truth JSON")
    flags(lo, *CLIENT, help={"http": THROUGH_API})
    lo.add_argument("--quiet", action="store_true", help="no progress on stderr")
    lo.set_defaults(func=run)


def run(args) -> int:
    settings = settings_from(args)
    frames_in, total, what = rec.query_frames(args.query, settings, args.image_topic, args.pose_topic, args.every)
    if args.mcap and not str(args.mcap).endswith(".mcap"):
        raise CLIError(f"--mcap {args.mcap}: name the run's file *.mcap")
    say = Reporter(args.quiet)
    pacer = rec.Pacer(args.rate)
    frames: list[dict] = []
    query_poses: list[dict | None] = []
    options = {}
    if args.techniques:
        options["techniques"] = techniques_from(args.techniques, settings)
    if args.budget_ms:
        options["latency_budget_ms"] = args.budget_ms
    if args.method:
        options["method"] = args.method
    of = f"/{total}" if total else ""
    with grpc_client(settings) as client:
        with client.session(args.robot_id, args.map, reset=not args.resume, **options) as session:
            version = session.info["map_version"]
            say(f"session {session.info['session_id']} on {args.map} v{version} "
                f"({session.info['n_places']} places, techniques {', '.join(session.info['techniques'])}); "
                f"streaming {what}" + (" at the recorded rate" if pacer.recorded else ""))
            run = None
            if args.mcap:
                from ..recordings import RunWriter

                run = RunWriter(args.mcap, args.map, version)
            with run if run is not None else nullcontext():
                for i, frame in enumerate(frames_in):
                    pacer.wait(frame.stamp_ns)
                    answer = session.localize(frame.data)
                    answer.setdefault("pose", None)  # every answer has the key; a frame's error answer matched no place
                    if frame.stamp_ns is not None:
                        answer["stamp_ns"] = frame.stamp_ns
                    if frame.pose is not None:
                        answer["query_pose"] = frame.pose
                    frames.append(answer)
                    query_poses.append(frame.pose)
                    if run is not None:
                        run.write(frame.stamp_ns if frame.stamp_ns is not None else time.time_ns(), frame.data,
                                  answer, frame.pose)
                    if "error" in answer:
                        say(f"frame {answer['seq']}: {answer['error']}: {answer['message']}")
                    elif i % 25 == 0 or (total and i == total - 1):
                        say(f"frame {i + 1}{of}: place {answer['place_index']} ({answer['technique']}, "
                            f"{answer['latency_ms']:.1f} ms)" + (f", at {rec.pose_text(answer['pose'])}"
                                                                  if answer.get("pose") else ""))
            for move in getattr(session, "failovers", ()):  # every one, never throttled away
                say.line(f"frame {move['seq']}: {move['from']} failed; resumed on {move['to']} after "
                         f"{move['seconds']:.1f} s ({move['frames']} frames kept)")
    say.close()
    errors = rec.localize_errors(frames, query_poses)
    if args.json:
        doc: dict = {"frames": frames}
        if errors is not None:
            doc["position_error"] = errors
        write_json(args.json, doc)
    _summary(args, frames, errors)
    return 0


def _summary(args, frames: list[dict], errors: dict | None) -> None:
    answered = [f for f in frames if "error" not in f]
    print(f"{len(answered)}/{len(frames)} frames answered" + (f"; written to {args.mcap}" if args.mcap else ""))
    if answered and answered[-1].get("pose") is not None:
        print(f"last answer: place {answered[-1]['place_index']} at {rec.pose_text(answered[-1]['pose'])}")
    if errors is not None:
        print(f"position error over {errors['frames']} frames with poses: median "
              f"{metres(errors['position_error_median_m'])}, within 5 m {errors['within_5m']:.3f}, "
              f"10 m {errors['within_10m']:.3f}, 25 m {errors['within_25m']:.3f}")
    if args.tolerance is not None or args.ground_truth:
        from ..vpr.metrics import GroundTruth

        matches = [f.get("place_index", -1) for f in frames]
        n_ref = max(max(matches) + 1, len(frames))
        gt = (GroundTruth.from_json(args.ground_truth) if args.ground_truth
              else GroundTruth.from_tolerance(len(frames), n_ref, args.tolerance))
        correct = sum(gt.is_correct(q, m) for q, m in enumerate(matches) if m >= 0)
        print(f"R@1 {correct / len(frames):.3f}")
