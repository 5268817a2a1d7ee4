"""``vprloc map create|train|extend|list|show|delete``: maps and their versions.

``create`` stores a new version from a folder of images or a recording, ``train`` fits its
techniques (here, as a job of this process, or as a server's job with ``--http``), ``extend`` makes a
version holding a ready version's places plus new ones and trains it like its base; ``list``,
``show`` and ``delete`` act on the data directory or through the API (:mod:`service.cli.target`).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from . import recordings as rec
from .failures import CLIError
from .output import Reporter, poses_note, size, table, when
from .parsing import count, non_negative_int, technique_params
from .remote import api_client, dashboard_url, follow_job, read_upload
from .settings import CLIENT, STORE, THROUGH_API, flags, settings_from, techniques_from
from .target import Here, Local, fetch, manage_flags, manager
from .training import train_here


def register(sub) -> None:
    maps = sub.add_parser("map", help="maps: create, train, list, show, delete").add_subparsers(
        dest="map_command", required=True)

    def client_flags(p):
        flags(p, *STORE, *CLIENT, help={"http": THROUGH_API})
        p.add_argument("--quiet", action="store_true", help="no progress on stderr")

    mc = maps.add_parser("create", help="create a new map version from a folder of reference images")
    mc.add_argument("name")
    mc.add_argument("--reference", required=True, help="folder of reference images (route order = filename order), "
                                                        "or a recording (with --image-topic)")
    mc.add_argument("--place-names", help="text file, one place name per line (default: the file names; for a "
                                          "recording, the message index and time)")
    rec.flags(mc, "the recording")
    client_flags(mc)
    mc.set_defaults(func=create)
    mt = maps.add_parser("train", help="train a map version's techniques")
    mt.add_argument("name")
    mt.add_argument("--version", type=non_negative_int, help="default: the newest version")
    mt.add_argument("--techniques", help="comma-separated (default: VPRLOC_DEFAULT_TECHNIQUES)")
    mt.add_argument("--seed", type=non_negative_int, default=0)
    mt.add_argument("--params", type=technique_params, metavar="JSON",
                    help='per-technique parameters, e.g. \'{"region_drosonet": {"epochs": 40}}\' '
                         '(checked before training)')
    mt.add_argument("--wait", action="store_true", help="with --http: follow the job's progress until it ends")
    client_flags(mt)
    mt.set_defaults(func=train, computes=True)

    me = maps.add_parser("extend", help="a new version: the newest ready version's places plus new ones")
    me.add_argument("name")
    me.add_argument("--reference", required=True,
                    help="folder of the new places' images (route order = filename order), or a recording "
                         "(with --image-topic)")
    me.add_argument("--base-version", type=non_negative_int, help="default: the newest ready version")
    rec.flags(me, "the recording")
    me.add_argument("--wait", action="store_true", help="with --http: wait for the training job to finish")
    client_flags(me)
    me.set_defaults(func=extend)

    ml = maps.add_parser("list", help="list maps: versions, the one robots use, the newest one's state")
    manage_flags(ml)
    ml.set_defaults(func=list_maps)
    ms = maps.add_parser("show", help="a map's versions: status, places, models, fit times")
    ms.add_argument("name")
    manage_flags(ms)
    ms.set_defaults(func=show)
    md = maps.add_parser("delete", help="delete a map (or one --version); refused while in use")
    md.add_argument("name")
    md.add_argument("--version", type=count, help="delete only this version")
    manage_flags(md, json_flag=False)
    md.set_defaults(func=delete)


def create(args) -> int:
    from ..ops import maps as map_ops

    settings = settings_from(args)
    names = None
    if args.place_names:
        names = [line.strip() for line in Path(args.place_names).read_text().splitlines() if line.strip()]
    if settings.http:
        recording = rec.check_flags(args.reference, "--reference", args.image_topic, args.pose_topic, args.every,
                                    args.poses)
        with api_client(settings) as api:
            if recording:
                info = api.create_map(args.name, recording=rec.upload_parts(args.reference),
                                      image_topic=args.image_topic, pose_topic=args.pose_topic, every=args.every,
                                      place_names=names)
            else:
                info = api.create_map(args.name, read_upload(args.reference), place_names=names,
                                      poses_csv=rec.poses_csv_part(args.poses))
        print(f"map {info['map']} version {info['version']}: {info['n_places']} places, status {info['status']}"
              f"{poses_note(info)}")
        return 0
    say = Reporter(args.quiet)
    ref = rec.load(args.reference, "--reference", settings, args.image_topic, args.pose_topic, args.every,
                   args.poses, say=say)
    if ref.source.get("format"):
        say.line(ref.describe())
    with Here(settings) as here:
        info = map_ops.create_version(here.ops, args.name, ref.images, place_names=names or ref.names,
                                   description=ref.description, place_poses=ref.poses)
    print(f"map {info.map} version {info.version}: {info.n_places} places, status {info.status}"
          f"{poses_note({'poses': info.poses})}")
    return 0


def train(args) -> int:
    settings = settings_from(args)
    techniques = techniques_from(args.techniques, settings)
    say = Reporter(args.quiet)
    if settings.http:
        with api_client(settings) as api:
            job = api.train_map(args.name, args.version, techniques, params=args.params, seed=args.seed)
            print(f"training job {job['id']} queued for map {job['map']} v{job['version']}: "
                  f"{dashboard_url(settings, job)}")
            if not args.wait:
                print(f"follow it with: vprloc jobs logs {job['id']} --follow", file=sys.stderr)
                return 0
            job = follow_job(api, job["id"], say)
            print(f"training job {job['id']}: {job['status']}" + (f": {job['error']}" if job["error"] else ""))
            return 0 if job["status"] == "succeeded" else 1
    with Local(settings) as local:
        return train_here(local.ops, args.name, args.version, techniques, args.seed, say, args.params)


def extend(args) -> int:
    from ..ops import maps as map_ops

    settings = settings_from(args)
    if settings.http:  # upload the new places as a version extending the base, then train it like the base
        return _extend_over_http(args, settings)
    # here: the new version, then its training as a job of this process, as `map train` does
    say = Reporter(args.quiet)
    new = rec.load(args.reference, "--reference", settings, args.image_topic, args.pose_topic, args.every,
                   args.poses, say=say)
    if new.source.get("format"):
        say.line(new.describe())
    t0 = time.perf_counter()
    with Local(settings) as local:
        base = _extend_base(local.ops, args.name, args.base_version)
        created = map_ops.create_version(local.ops, args.name, new.images, place_names=new.names,
                                         extends=base.version, place_poses=new.poses)
        params = {n: {k: v for k, v in r.params.items() if k != "indices_sha"} for n, r in base.techniques.items()}
        return train_here(local.ops, args.name, created.version, tuple(base.techniques), 0, say, params,
                          done=lambda info, job_id: f"map {info.map} version {info.version}: {info.status}, "
                          f"{info.n_places} places ({info.description}) in {time.perf_counter() - t0:.1f} s; "
                          f"job {job_id}")


def _extend_over_http(args, settings) -> int:
    recording = rec.check_flags(args.reference, "--reference", args.image_topic, args.pose_topic, args.every,
                                args.poses)
    with api_client(settings) as api:
        versions = api.get_map(args.name)["versions"]
        ready = [v for v in versions if v["status"] == "ready"]
        base = next((v for v in versions if v["version"] == args.base_version), None) if args.base_version \
            else (ready[-1] if ready else None)
        if base is None or base["status"] != "ready":
            which = f"v{args.base_version} is not a ready version" if args.base_version else "no ready version"
            raise CLIError(f"map {args.name}: {which} to extend")
        if recording:
            created = api.create_map(args.name, extends=base["version"], recording=rec.upload_parts(args.reference),
                                     image_topic=args.image_topic, pose_topic=args.pose_topic, every=args.every)
        else:
            created = api.create_map(args.name, read_upload(args.reference), extends=base["version"],
                                     poses_csv=rec.poses_csv_part(args.poses))
        params = {n: {k: v for k, v in t["params"].items() if k != "indices_sha"}
                  for n, t in base["techniques"].items()}
        job = api.train_map(args.name, created["version"], list(base["techniques"]), params)
        print(f"map {args.name} version {created['version']}: {created['n_places']} places "
              f"({created['description']}); training job {job['id']} queued")
        if args.wait:
            job = api.wait_job(job["id"], progress=Reporter(args.quiet))
            print(f"training job {job['id']}: {job['status']}")
            return 0 if job["status"] == "succeeded" else 1
    return 0


def _extend_base(ops, name: str, base_version: int | None):
    """The ready version a local `map extend` grows (default: the newest ready one)."""
    from ..ops import maps as map_ops
    from ..ops import versions
    from ..store import VersionNotReady

    if base_version is None:
        ready = [v for v in map_ops.read(ops, name).versions if v.ready]
        if not ready:
            raise VersionNotReady(f"map '{name}' has no ready version to extend")
        return ready[-1]
    base = versions.read(ops, name, base_version)
    if not base.ready:
        raise VersionNotReady(f"map '{name}' v{base_version} is {base.status}, not a ready version to extend")
    return base


def list_maps(args) -> int:
    maps = fetch(args, lambda where: where.list_maps())
    if maps is None:
        return 0
    rows = []
    for m in maps:
        newest = m["versions"][-1] if m["versions"] else None
        rows.append((m["name"], str(len(m["versions"])), f"v{m['ready_version']}" if m["ready_version"] else "-",
                     f"v{newest['version']} {newest['status']}" if newest else "-",
                     str(newest["n_places"]) if newest else "-",
                     ",".join(newest["techniques"]) if newest and newest["techniques"] else "-"))
    table(("MAP", "VERSIONS", "SERVING", "NEWEST", "PLACES", "TECHNIQUES"), rows,
          "no maps yet: vprloc map create NAME --reference DIR")
    return 0


def show(args) -> int:
    m = fetch(args, lambda where: where.get_map(args.name))
    if m is None:
        return 0
    serving = f"robots localize against v{m['ready_version']}" if m["ready_version"] else "no version is ready yet"
    print(f"map {m['name']}: {len(m['versions'])} version(s), {serving}")
    rows = []
    for v in m["versions"]:
        models = sum(t.get("bytes") or 0 for t in v["techniques"].values())
        techniques = ", ".join(f"{name} {t['fit_seconds']:.1f}s" if t.get("fit_seconds") is not None else name
                               for name, t in v["techniques"].items()) or "-"
        rows.append((f"v{v['version']}", v["status"], str(v["n_places"]), _poses_cell(v), when(v["created_at"]),
                     size(models), techniques + (f" ({v['error']})" if v.get("error") else "")))
    table(("VERSION", "STATUS", "PLACES", "POSES", "CREATED", "MODELS", "TECHNIQUES (fit time)"), rows,
          "(no versions)")
    return 0


def _poses_cell(version: dict) -> str:
    """``map show``'s POSES column: ``xyz (map)``, ``geo``, or ``none``."""
    poses = version.get("poses") if version.get("has_poses") else None
    if not poses:
        return "none"
    return poses["kind"] + (f" ({poses['frame_id']})" if poses.get("frame_id") and poses["kind"] == "xyz" else "")


def delete(args) -> int:
    with manager(args) as where:
        if args.version is not None:
            where.delete_version(args.name, args.version)
            print(f"deleted map {args.name} v{args.version}")
        else:
            where.delete_map(args.name)
            print(f"deleted map {args.name} and all its versions")
    return 0
