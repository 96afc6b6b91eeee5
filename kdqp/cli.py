"""The ``kdqp`` command line.

::

    kdqp serve [--host 127.0.0.1] [--port 8000] [--workers 2]
    kdqp plan request.json [-o result.json] [--server URL] [--token T] [--plot out.png]
    kdqp plan request.json --export ros|csv|rosbag [--robot NAME] [-o PATH]
    kdqp plan --batch requests.jsonl [-o results.jsonl] [--ray [ADDRESS]] [--deadline S]
    kdqp robots [NAME] [--server URL]
    kdqp bench [--script PATH] [ARGS...]
    kdqp view request.json result.json [--html out.html] [--server URL --job ID]

Exit codes: 0 success; 1 the plan ended ``infeasible`` or ``solver_failed`` (the
partial result is still written); 2 bad input (usage, unreadable or invalid request,
planning error); 3 the service failed or could not be reached.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from kdqp.jsonfile import JsonFileError, read_json_object

EXIT_OK, EXIT_PLAN, EXIT_INPUT, EXIT_SERVICE = 0, 1, 2, 3


class CliError(Exception):
    """A failure to report on stderr with an exit code."""

    def __init__(self, message: str, code: int = EXIT_INPUT) -> None:
        super().__init__(message)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kdqp", description="Redundancy resolution of "
                                     "cooperating robot arms (Kirchhoff–Davies networks + QPs).")
    from kdqp import __version__

    parser.add_argument("--version", action="version", version=f"kdqp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP planning service")
    serve.add_argument("--host", help="bind address (default KDQP_HOST or 127.0.0.1)")
    serve.add_argument("--port", type=int, help="TCP port (default KDQP_PORT or 8000)")
    serve.add_argument("--workers", type=int, help="planning worker processes "
                       "(default KDQP_WORKERS or 2)")

    plan = sub.add_parser("plan", help="plan a request (in process or through a service)")
    plan.add_argument("request", nargs="?", help="request JSON file ('-' for stdin)")
    plan.add_argument("-o", "--output", help="write the result JSON here (default: stdout)")
    plan.add_argument("--server", help="service URL, e.g. http://127.0.0.1:8000 "
                      "(default: plan in this process)")
    plan.add_argument("--token", default=os.environ.get("KDQP_API_TOKEN"),
                      help="bearer token of the service (default KDQP_API_TOKEN)")
    plan.add_argument("--plot", help="save a plot of the joint trajectories (PNG)")
    urdf = plan.add_argument_group("URDF robots (converted here, meshes and hulls included)")
    urdf.add_argument("--package-dir", action="append", default=[], metavar="[PKG=]DIR",
                      help="where package:// mesh URIs resolve: a folder holding packages, "
                           "or PKG=DIR for one package (repeatable)")
    urdf.add_argument("--mesh-dir", help="folder relative mesh paths of URDF text resolve from")
    urdf.add_argument("--max-hull-vertices", type=int, default=None,
                      help="vertex budget of each mesh's convex hull (default 32)")
    bar = plan.add_mutually_exclusive_group()
    bar.add_argument("--progress", dest="progress", action="store_true", default=None,
                     help="show a progress bar (default: when stderr is a terminal)")
    bar.add_argument("--no-progress", dest="progress", action="store_false")
    from kdqp.batch_cli import register as register_batch  # kdqp plan --batch (its own module)
    register_batch(plan)
    from kdqp.export_cli import add_arguments as add_export  # kdqp plan --export
    add_export(plan)

    robots = sub.add_parser("robots", help="list the shipped robot models, or print one")
    robots.add_argument("name", nargs="?", help="print this model as a request fragment")
    robots.add_argument("--server", help="ask this service instead of the local library")
    robots.add_argument("--token", default=os.environ.get("KDQP_API_TOKEN"))

    bench = sub.add_parser("bench", help="run examples/benchmark.py")
    bench.add_argument("--script", help="benchmark script to run instead of "
                       "examples/benchmark.py")
    bench.add_argument("args", nargs=argparse.REMAINDER, help="passed to the benchmark")
    from kdqp.viewer.cli import register as register_view  # kdqp view (its own module)
    register_view(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line.

    Args:
        argv: Arguments (default ``sys.argv[1:]``).

    Returns:
        The exit code.
    """
    args = _parser().parse_args(argv)
    try:
        if args.command == "serve":
            return _serve(args)
        if args.command == "plan":
            return _plan(args)
        if args.command == "robots":
            return _robots(args)
        if args.command == "view":
            return int(args.run(args))
        return _bench(args)
    except CliError as exc:
        print(f"kdqp {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print(f"kdqp {args.command}: interrupted", file=sys.stderr)
        return 130


def _serve(args: argparse.Namespace) -> int:
    try:
        from kdqp.service.connection import run
        from kdqp.service.settings import Settings
    except ImportError as exc:
        raise CliError(f"the service needs the server extra: pip install 'kdqp[server]' "
                       f"({exc})") from None
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port),
                                   ("workers", args.workers)) if v is not None}
    try:
        settings = Settings(**overrides)
    except Exception as exc:  # pydantic ValidationError: bad flag or KDQP_* variable
        raise CliError(f"invalid settings: {exc}") from None
    run(settings)  # uvicorn with the connection limits
    return EXIT_OK


def _read_request(path: str) -> dict[str, Any]:
    try:
        return read_json_object(path, noun="a request")
    except JsonFileError as exc:
        raise CliError(str(exc)) from None


def _plan(args: argparse.Namespace) -> int:
    from kdqp.errors import KdqpError

    if args.batch is not None:
        from kdqp.batch_cli import run as run_batch

        return run_batch(args)
    if args.request is None:
        raise CliError("give a request file (or --batch FILE.jsonl)")
    request = _read_request(args.request)
    show = sys.stderr.isatty() if args.progress is None else args.progress
    try:
        if args.server:
            from kdqp.client import Client, RemoteError

            with Client(args.server, token=args.token, **_urdf_options(args)) as client:
                try:
                    result = client.plan(request, progress=show)
                except RemoteError as exc:
                    code = EXIT_INPUT if exc.status in (413, 415, 422) else EXIT_SERVICE
                    raise CliError(_every_error(exc), code) from None
        else:
            from kdqp.api import plan
            from kdqp.models.convert import convert_request

            local = convert_request(request, **_urdf_options(args))
            result = _plan_locally(plan, local.request, show)
            result.diagnostics.setup_time_s += local.setup_time_s
    except KdqpError as exc:
        raise CliError(_every_error(exc)) from None
    text = result.model_dump_json(fallback=_to_list)
    if args.export:  # kdqp plan --export FORMAT: the export replaces the result JSON
        from kdqp.export_cli import write as write_export

        try:
            write_export(result, args)
        except KdqpError as exc:
            raise CliError(str(exc)) from None
    elif args.output:
        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise CliError(f"cannot write {args.output}: {exc.strerror or exc}") from None
    else:
        sys.stdout.write(text + "\n")
    if args.plot:
        _plot(result, args.plot, request)
    steps = len(result.t)
    print(f"kdqp plan: {result.status}: {steps} samples, {len(result.robots)} robots"
          + (f", failed at step {result.failed_step}" if result.failed_step is not None else "")
          + (f" ({result.message})" if result.message else ""), file=sys.stderr)
    return EXIT_OK if result.status == "ok" else EXIT_PLAN


def _every_error(exc: Exception) -> str:
    """The error's text, then each invalid field of a request error on its own line."""
    found = getattr(exc, "errors", None)
    if not isinstance(found, list) or len(found) < 2:
        return str(exc)
    lines = [f"  {e.get('field')}: {e.get('reason')}" for e in found if isinstance(e, dict)]
    return "\n".join([f"{len(lines)} invalid fields:", *lines])


def _to_list(value: Any) -> Any:
    """JSON fallback for numpy arrays (client results carry arrays)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value).__name__}")


def _urdf_options(args: argparse.Namespace) -> dict[str, Any]:
    """The URDF conversion options of ``kdqp plan`` (:func:`kdqp.models.convert_request`)."""
    packages: dict[str, str] = {}
    folders: list[str] = []
    for item in args.package_dir:
        name, sep, folder = item.partition("=")
        if sep:
            packages[name] = folder
        else:
            folders.append(item)
    if packages and folders:
        raise CliError("--package-dir: give either folders or PKG=DIR pairs, not both")
    options: dict[str, Any] = {"package_dirs": packages or folders, "mesh_dir": args.mesh_dir}
    if args.max_hull_vertices is not None:
        from kdqp.models.hulls import check_budget

        try:
            options["max_hull_vertices"] = check_budget(args.max_hull_vertices)
        except ValueError as exc:
            raise CliError(f"--max-hull-vertices: {exc}") from None
    return options


def _plan_locally(plan: Any, request: Any, show: bool) -> Any:
    if not show:
        return plan(request)
    from tqdm import tqdm

    bar: Any = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, unit="sample", desc="planning", leave=False)
        bar.n = done
        bar.refresh()

    try:
        return plan(request, progress=progress)
    finally:
        if bar is not None:
            bar.close()


def _plot(result: Any, path: str, request: dict[str, Any] | None = None) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CliError("--plot needs matplotlib: pip install 'kdqp[plot]'") from None
    fig = plot_figure(result, _joint_units(request))
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def _joint_units(request: dict[str, Any] | None) -> list[list[str]] | None:
    """Per robot and joint, ``"m"`` (prismatic) or ``"rad"``, or ``None`` if unknown."""
    if request is None:
        return None
    try:
        from kdqp.compile import compile_request

        robots = compile_request(request).system.robots
    except Exception:  # the plan ran, so this does not fail; if it does, units stay open
        return None
    return [["m" if j.type.value == "prismatic" else "rad" for j in r.joints] for r in robots]


def plot_figure(result: Any, units: list[list[str]] | None = None) -> Any:
    """Joint positions over time: a row per robot and unit ([m], [rad]), the legend
    outside the curves, line styles cycled with the colours.

    Args:
        result: A plan result.
        units: Per robot and joint, ``"m"`` or ``"rad"`` (``None``: one axis per robot
            labelled ``q [rad] / [m]``).
    """
    import matplotlib.pyplot as plt
    import numpy as np

    res = result.arrays()
    rows: list[tuple[Any, list[int], str]] = []
    for i, robot in enumerate(res.robots):
        q = np.atleast_2d(robot.q)
        n = q.shape[1] if q.size else 0
        kinds = ["rad / m"] if units is None else [u for u in ("m", "rad") if u in units[i]]
        for unit in kinds:
            joints = [j for j in range(n) if units is None or units[i][j] == unit]
            rows.append((robot, joints, unit))
    fig, axes = plt.subplots(max(len(rows), 1), 1, squeeze=False, sharex=True,
                             figsize=(9, 2.5 * max(len(rows), 1)))
    styles = ("-", "--", "-.", ":")
    for ax, (robot, joints, unit) in zip(axes[:, 0], rows, strict=False):
        q = np.atleast_2d(robot.q)
        for k, j in enumerate(joints):
            ax.plot(res.t, q[:, j], color=f"C{j % 10}", ls=styles[k % len(styles)],
                    label=f"q{j + 1}")
        ax.set_title(robot.name)
        ax.set_ylabel("q [rad] / [m]" if unit == "rad / m" else f"q [{unit}]")
        if joints:
            ax.legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1, 0].set_xlabel("t [s]")
    return fig


def _robots(args: argparse.Namespace) -> int:
    from kdqp.errors import KdqpError

    if args.server:
        from kdqp.client import Client, RemoteError

        try:
            with Client(args.server, token=args.token) as client:
                if args.name:
                    print(client.robot(args.name).model_dump_json(indent=2, exclude_none=True))
                else:
                    print("\n".join(client.robots()))
        except RemoteError as exc:
            raise CliError(str(exc), EXIT_INPUT if exc.status == 404 else EXIT_SERVICE) from None
        return EXIT_OK
    from kdqp import models

    if args.name:
        try:
            print(models.load(args.name).model_dump_json(indent=2, exclude_none=True))
        except KdqpError as exc:
            raise CliError(exc.message) from None
    else:
        print("\n".join(models.names()))
    return EXIT_OK


def benchmark_script() -> Path | None:
    """``examples/benchmark.py`` of the source tree (or the working directory), if any."""
    for root in (Path(__file__).resolve().parents[1], Path.cwd()):
        script = root / "examples" / "benchmark.py"
        if script.is_file():
            return script
    return None


def _bench(args: argparse.Namespace) -> int:
    script = Path(args.script) if args.script else benchmark_script()
    if script is None or not script.is_file():
        raise CliError(f"{script or 'examples/benchmark.py'} not found (run from a source "
                       "checkout)")
    extra = [a for a in args.args if a != "--"]
    cwd = script.resolve().parents[1] if script.resolve().parent.name == "examples" else None
    return subprocess.call([sys.executable, str(script), *extra], cwd=cwd)


if __name__ == "__main__":
    sys.exit(main())
