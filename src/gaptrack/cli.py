"""The ``gaptrack`` command line: parses, calls the library, reports.

Errors derived from :class:`gaptrack.errors.GaptrackError` are printed as one line with
a hint and exit non-zero; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import Annotated, Any

import typer

from gaptrack import __version__
from gaptrack.errors import GaptrackError

app = typer.Typer(
    name="gaptrack",
    help="Multi-camera BEEtag motion capture and gap-traversal analysis.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
tags_app = typer.Typer(help="BEEtag code lists and printable sheets.", no_args_is_help=True)
app.add_typer(tags_app, name="tags")

_state = {"debug": False}


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gaptrack {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """gaptrack: detect BEEtags, calibrate cameras, reconstruct and analyse gap trials."""
    _state["debug"] = debug


def reports_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Turn a GaptrackError into a one-line message, a hint and exit code 1."""

    @wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except GaptrackError as err:
            if _state["debug"]:
                raise
            typer.secho(f"error: {err}", err=True, fg=typer.colors.RED)
            if err.hint:
                typer.echo(f"hint: {err.hint}", err=True)
            sys.exit(err.exit_code)

    return wrapper


@tags_app.command("list")
@reports_errors
def tags_list(
    list_name: Annotated[
        str, typer.Option("--list", help="Code list: master, rotation-safe or robust.")
    ] = "master",
) -> None:
    """Print the IDs of a BEEtag code list, one per line."""
    from gaptrack.tags import code_list

    typer.echo("\n".join(map(str, code_list(list_name))))


def _start_workers(jobs: int | None, trials: bool) -> None:
    """Start the workers' fork server now, so that its imports overlap the command's own;
    each worker also re-imports this module (the ``gaptrack`` script's), so it is preloaded."""
    import os

    from gaptrack.workers import DETECTION_MODULES, TRIAL_MODULES, start_workers

    if (jobs or os.cpu_count() or 1) > 1:
        start_workers(("gaptrack.cli", *(TRIAL_MODULES if trials else DETECTION_MODULES)))


def _progress_bar(description: str):
    """A rich progress bar on stderr; returns (context manager, callback(done, total))."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), console=Console(stderr=True), transient=True)
    task = bar.add_task(description, total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return bar, update


@tags_app.command("print")
@reports_errors
def tags_print(
    ids: Annotated[str, typer.Argument(help="IDs to print, e.g. '1,5,10-20'.")],
    size_mm: Annotated[float, typer.Option("--size-mm", help="Side of the black square, mm.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="sheet.pdf, .svg or .png")],
    list_name: Annotated[
        str, typer.Option("--list", help="Code list the IDs come from.")
    ] = "master",
    paper: Annotated[str, typer.Option(help="A4 or Letter.")] = "A4",
    dpi: Annotated[int, typer.Option(help="Resolution of PNG sheets.")] = 600,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing sheet.")] = False,
) -> None:
    """Write a printable sheet of tags at exact physical size (print at 100 %)."""
    from gaptrack.io.atomic import check_writable
    from gaptrack.tags.printing import make_sheet, parse_ids

    check_writable(output, force=force)
    layout = make_sheet(parse_ids(ids), size_mm, output, paper=paper, list_name=list_name,
                        dpi=dpi)
    files = ", ".join(str(f) for f in layout.files)
    typer.echo(f"wrote {len(layout.tags)} tags of {size_mm:g} mm on {layout.n_pages} page(s): "
               f"{files}")


@app.command()
@reports_errors
def detect(
    inputs: Annotated[list[Path], typer.Argument(
        help="Images, videos, frame folders or MRAW/CINE files (camera = file stem).")],
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="detections.parquet to write.")
    ] = None,
    list_name: Annotated[str, typer.Option("--list", help="master, rotation-safe or robust.")] = (
        "master"),
    ids: Annotated[
        Path | None, typer.Option("--ids", help="Text file of the IDs in use (overrides --list).")
    ] = None,
    threshold: Annotated[
        float | None, typer.Option(help="Manual threshold 0..1 of the stored grey levels "
                                   "(H.264 video: 16/255 is black, 235/255 white; "
                                   "default: automatic).")
    ] = None,
    min_side_px: Annotated[float, typer.Option(help="Smallest tag side to find, px.")] = 10.0,
    jobs: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = (
        None),
    as_json: Annotated[bool, typer.Option("--json", help="Print detections as JSON.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the output.")] = False,
) -> None:
    """Detect BEEtags in every frame of images and videos."""
    import json

    _start_workers(jobs, trials=False)
    from gaptrack.io.atomic import check_writable
    from gaptrack.io.tables import DETECTIONS, write_table
    from gaptrack.tags.run import DetectOptions, detect_files, read_id_file

    if output is None and not as_json:
        raise typer.BadParameter("give -o detections.parquet, --json, or both")
    if output is not None:
        check_writable(output, force=force)
    options = DetectOptions(list_name, read_id_file(ids) if ids else None, threshold,
                            min_side_px)
    bar, update = _progress_bar("detecting")
    with bar:
        table = detect_files(inputs, options, jobs=jobs, progress=update)
    if output is not None:
        write_table(table, output, DETECTIONS, force=force)
        typer.echo(f"{len(table)} detections in {len(inputs)} file(s) -> {output}", err=as_json)
    if as_json:
        records = [
            {"source": r.source, "camera": r.camera, "frame": int(r.frame),
             "tag_id": int(r.tag_id),
             "corners": [[float(getattr(r, f"u{i}")), float(getattr(r, f"v{i}"))]
                         for i in range(4)],
             "centre": [float(r.uc), float(r.vc)], "hamming": int(r.hamming),
             "quality": float(r.quality)}
            for r in table.itertuples(index=False)
        ]
        typer.echo(json.dumps(records))


@app.command()
@reports_errors
def simulate(
    output: Annotated[Path, typer.Option("-o", "--output", help="Session folder to write.")],
    preset: Annotated[str, typer.Option(help="animal, robot or tailed-robot.")] = "animal",
    gap_length_bl: Annotated[
        list[float] | None,
        typer.Option(help="Gap length in body lengths; repeat for several trials."),
    ] = None,
    cliff: Annotated[bool, typer.Option(help="Add a trial over an infinite gap.")] = False,
    tail: Annotated[
        list[str] | None,
        typer.Option(help="tailed-robot: on (actuated before the gap) or off (at rest); "
                          "repeat for both: every gap is run once per value (default on)."),
    ] = None,
    speed_m_s: Annotated[
        float | None, typer.Option(help="Running speed (default: the preset's).")
    ] = None,
    pitch_deg: Annotated[float, typer.Option(help="Mean body pitch on approach.")] = 10.0,
    heading_deg: Annotated[float, typer.Option(help="Heading relative to +x.")] = 0.0,
    frames: Annotated[int, typer.Option(help="Frames per trial video.")] = 250,
    noise: Annotated[float, typer.Option(help="Sensor noise sigma, grey levels.")] = 2.0,
    supersample: Annotated[int, typer.Option(help="Antialiasing samples per pixel axis.")] = 3,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    jobs: Annotated[int, typer.Option(help="Trials rendered in parallel.")] = 1,
    hazards: Annotated[
        str | None,
        typer.Option(help="Footage hazards: none or realistic (default: the preset's)."),
    ] = None,
    tag_margin: Annotated[
        int | None, typer.Option(help="White cells around the body tag; 0: cut at its border.")
    ] = None,
    body_albedo: Annotated[float | None, typer.Option(help="Body albedo (0-1).")] = None,
    white_level: Annotated[
        float | None, typer.Option(help="Grey level of paper white (exposure, 8-bit).")
    ] = None,
    blur_sigma: Annotated[float | None, typer.Option(help="Defocus blur sigma, px.")] = None,
    specular: Annotated[
        float | None, typer.Option(help="Tag highlight strength, in paper whites.")
    ] = None,
    antenna: Annotated[
        bool | None,
        typer.Option("--antenna/--no-antenna", help="An antenna swinging over the tag."),
    ] = None,
    crf: Annotated[int | None, typer.Option(help="H.264 quality of the videos (0-51).")] = None,
    media: Annotated[str, typer.Option(
        "--format", help="Trial media: mp4 (H.264), png-sequence (8-bit frames) or "
                         "png12-sequence (16-bit PNG of 12-bit values).")] = "mp4",
    lateral_elevation: Annotated[float | None, typer.Option(
        help="Degrees above the surface of the lateral camera (default about 30; 10-15: a "
             "side camera that sees the grid's tower tops edge-on).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing session.")] = False,
) -> None:
    """Render a synthetic session: calibration images, trial videos, truth and a config.

    --hazards and the options after it set the hazards of real footage (docs/studio.md).
    """
    import numpy as np

    from gaptrack.synth.hazards import Hazards
    from gaptrack.synth.presets import preset as get_preset
    from gaptrack.synth.studio import RenderSettings, simulate_session
    from gaptrack.synth.trial import TrialSpec

    studio = get_preset(preset)
    if lateral_elevation is not None:
        from dataclasses import replace

        if not 0 < lateral_elevation < 90:
            raise typer.BadParameter("--lateral-elevation must lie between 0 and 90 degrees")
        studio = replace(studio, lateral_elevation_deg=lateral_elevation)
    if tail and studio.body.tail is None:
        raise typer.BadParameter(f"--tail: the {studio.name} preset has no tail")
    if any(t not in ("on", "off") for t in tail or ()):
        raise typer.BadParameter("--tail must be on or off")
    b = studio.body.length_m
    gaps = list(gap_length_bl or ([] if cliff else [0.8])) + ([float("inf")] if cliff else [])
    tails = list(dict.fromkeys(tail or ["on"])) if studio.body.tail is not None else [None]
    speed = studio.speed_m_s if speed_m_s is None else speed_m_s
    trials = []
    for k, gap in enumerate(gaps):
        name = "cliff" if not np.isfinite(gap) else f"gap{gap:g}bl"
        for choice in tails:
            spec = TrialSpec(gap * b, speed, np.radians(pitch_deg), np.radians(heading_deg),
                             n_frames=frames, phase=0.9 * k, tail_actuated=choice != "off")
            suffix = "" if choice is None else f"-tail-{choice}"
            trials.append((f"{studio.name}-{name}{suffix}", spec))
    base = studio.hazards if hazards is None else Hazards.named(hazards)
    chosen = base.override(tag_margin_cells=tag_margin, body_albedo=body_albedo,
                           white_level=white_level, blur_sigma_px=blur_sigma,
                           specular=specular, antenna=antenna, crf=crf)
    settings = RenderSettings(supersample=supersample, noise_sigma=noise, seed=seed,
                              hazards=chosen)
    bar = _progress_bar("rendering")[0]
    task = bar.task_ids[0]

    def update(trial: str, done: int, total: int) -> None:
        bar.update(task, description=f"rendering {trial}", completed=done, total=total)

    with bar:
        simulate_session(studio, trials, output, settings=settings, force=force, progress=update,
                         jobs=jobs, media=media)
    typer.echo(f"wrote {studio.name} session ({len(trials)} trial(s)) to {output}")


def _image_sizes(text: str | None, n: int) -> list[tuple[int, int]] | None:
    """Parse ``WxH`` (for every camera) or ``W1xH1,W2xH2,...``."""
    if text is None:
        return None
    try:
        sizes = [tuple(int(v) for v in part.lower().split("x")) for part in text.split(",")]
    except ValueError:
        sizes = []
    if not sizes or any(len(s) != 2 or min(s) <= 0 for s in sizes):
        raise typer.BadParameter(f"image size {text!r} must look like 2560x1600")
    if len(sizes) == 1:
        sizes = sizes * n
    if len(sizes) != n:
        raise typer.BadParameter(f"{len(sizes)} image sizes for {n} cameras")
    return sizes  # type: ignore[return-value]


def _print_report(cals) -> None:
    if any(c.mirrored for c in cals):
        typer.echo("the object frame is left-handed (mirrored): the cameras work in its "
                   "reflection y -> -y; coefficients, centres, exports and [track] are in "
                   "your frame, poses in the right-handed track frame (docs/calibration.md)")
    for c in cals:
        centre = ", ".join(f"{v:.4f}" for v in c.centre)
        worst = "; ".join(f"{lab} {r:.2f} px" for lab, r in c.worst_points())
        typer.echo(f"{c.camera.name}: RMSE {c.rmse_px:.3f} px over {c.n_points} points "
                   f"({len(c.outliers)} flagged), cond {c.condition_number:.3g}, "
                   f"centre ({centre}) m, f {c.camera.K[0, 0]:.1f} px; worst: {worst}")


@app.command()
@reports_errors
def calibrate(
    inputs: Annotated[
        list[Path] | None,
        typer.Argument(help="One image, short video or one-frame folder per camera (camera = "
                            "file stem)."),
    ] = None,
    object_: Annotated[
        str, typer.Option("--object", help="Lego grid .toml, x,y,z .csv, or a shipped name.")
    ] = "lego-grid-animal",
    output: Annotated[Path, typer.Option("-o", "--output", help="calibration.parquet")] = Path(
        "calibration.parquet"),
    points: Annotated[
        Path | None, typer.Option(help="Digitised image points (camN_X, camN_Y columns).")
    ] = None,
    profiles: Annotated[
        Path | None, typer.Option(help="DLTdv camera profiles to undistort the points.")
    ] = None,
    estimate_distortion: Annotated[
        bool | None, typer.Option(help="Estimate lens distortion (default for images and for "
                                       "points without --profiles).")
    ] = None,
    distortion: Annotated[
        str | None, typer.Option(help="Terms to estimate, e.g. k1,k2,p1,p2 (images) or all.")
    ] = None,
    image_size: Annotated[
        str | None, typer.Option(help="WxH for digitised points without profiles.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the output.")] = False,
) -> None:
    """Calibrate every camera (DLT + lens distortion) from grid images or digitised points."""
    import json

    from gaptrack.calibration import calibrate as cal
    from gaptrack.calibration import load_object
    from gaptrack.calibration.dlt import DISTORTION_TERMS
    from gaptrack.calibration.formats import read_calibration_points, read_profiles
    from gaptrack.io.atomic import check_writable

    check_writable(output, force=force)
    terms = None if distortion is None else tuple(
        DISTORTION_TERMS if distortion == "all" else distortion.split(","))
    if points is not None:
        if inputs:
            raise typer.BadParameter("give images or --points, not both")
        xyz, uv = read_calibration_points(object_, points)
        profs = read_profiles(profiles, n_cameras=uv.shape[1]) if profiles else None
        cals = cal.calibrate_points(
            xyz, uv, profiles=profs, image_sizes=_image_sizes(image_size, uv.shape[1]),
            estimate_distortion=profs is None if estimate_distortion is None
            else estimate_distortion)
    else:
        if not inputs:
            raise typer.BadParameter("give one image or video per camera, or --points")
        kwargs = {} if terms is None else {"distortion_terms": terms}
        cals = cal.calibrate_images(load_object(object_), {p.stem: p for p in inputs},
                                    estimate_distortion=estimate_distortion is not False,
                                    **kwargs)
    cal.write_calibration(cals, output, force=force)
    if as_json:
        typer.echo(json.dumps(cal.report(cals)))
    else:
        _print_report(cals)
        typer.echo(f"wrote {output}")


dlt_app = typer.Typer(help="Exchange DLT coefficients with DLTdv, easyWand and Argus.",
                      no_args_is_help=True)
app.add_typer(dlt_app, name="dlt")
_CONVENTION_HELP = "dltdv (DLTdv 5-7, easyWand: lower-left origin), dltdv8 or argus."


@dlt_app.command("export")
@reports_errors
def dlt_export(
    calibration: Annotated[Path, typer.Argument(help="calibration.parquet")],
    output: Annotated[Path, typer.Option("-o", "--output", help="NAME_dltCoefs.csv")],
    convention: Annotated[str, typer.Option("--format", help=_CONVENTION_HELP)] = "dltdv",
    profiles: Annotated[
        Path | None, typer.Option(help="Also write a DLTdv profile file (lens distortion).")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the outputs.")] = False,
) -> None:
    """Write a calibration's 11 DLT coefficients per camera for DLTdv/easyWand/Argus."""
    from gaptrack.calibration.calibrate import export_dlt, read_calibration, read_mirrored
    from gaptrack.io.atomic import check_writable

    check_writable(output, force=force)
    if profiles is not None:
        check_writable(profiles, force=force)
    cameras = read_calibration(calibration)
    export_dlt(cameras, output, convention=_convention(convention), profiles_path=profiles,
               mirrored=read_mirrored(calibration))
    typer.echo(f"wrote {len(cameras)} cameras to {output}")


@dlt_app.command("import")
@reports_errors
def dlt_import(
    coefficients: Annotated[Path, typer.Argument(help="*_dltCoefs.csv (11 rows x cameras)")],
    image_size: Annotated[str, typer.Option(help="WxH, or W1xH1,W2xH2,... per camera.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="calibration.parquet")],
    convention: Annotated[str, typer.Option("--format", help=_CONVENTION_HELP)] = "dltdv",
    names: Annotated[str | None, typer.Option(help="Camera names, comma-separated.")] = None,
    profiles: Annotated[Path | None, typer.Option(help="DLTdv profiles (distortion).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the output.")] = False,
) -> None:
    """Turn DLTdv/easyWand/Argus coefficients into a gaptrack calibration table."""
    from gaptrack.calibration.calibrate import import_dlt, write_calibration
    from gaptrack.calibration.formats import read_dlt_coefs, read_profiles
    from gaptrack.io.atomic import check_writable

    check_writable(output, force=force)
    n = read_dlt_coefs(coefficients).shape[1]
    cals = import_dlt(coefficients, image_sizes=_image_sizes(image_size, n),
                      names=names.split(",") if names else None,
                      convention=_convention(convention),
                      profiles=read_profiles(profiles, n_cameras=n) if profiles else None)
    write_calibration(cals, output, force=force)
    mirrored = " (left-handed object frame: mirrored, docs/calibration.md)" if any(
        c.mirrored for c in cals) else ""
    typer.echo(f"wrote {len(cals)} cameras to {output}{mirrored}")


def _convention(name: str) -> str:
    if name not in ("dltdv", "dltdv8", "argus"):
        raise typer.BadParameter(f"unknown format {name!r}: {_CONVENTION_HELP}")
    return name


@app.command()
@reports_errors
def reconstruct(
    videos: Annotated[
        list[Path] | None,
        typer.Argument(help="One video, frame folder or MRAW/CINE file per camera (camera = "
                            "stem); none: every trial of --config."),
    ] = None,
    config: Annotated[Path, typer.Option(help="Pipeline or session config (TOML).")] = Path(
        "session.toml"),
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")] = Path("out"),
    calibration: Annotated[
        Path | None,
        typer.Option(help="calibration.parquet (default: calibrate from the config's images)."),
    ] = None,
    jobs: Annotated[int | None, typer.Option(help="Worker processes (default: all cores).")] = (
        None),
    scheduler: Annotated[
        str | None,
        typer.Option(help="Session on Dask: a scheduler address (tcp://host:8786), or slurm / "
                          "pbs for a dask-jobqueue cluster of --jobs workers (\\[cluster] table "
                          "of the config). Needs gaptrack\\[cluster]."),
    ] = None,
    gap_length_m: Annotated[
        float | None,
        typer.Option(help="Single trial: gap length (inf: cliff) for kinematics and outcome."),
    ] = None,
    recording: Annotated[
        bool, typer.Option("--recording/--no-recording", help="Write recording.rrd (rerun).")
    ] = True,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing results.")] = False,
) -> None:
    """Detect tags and reconstruct tag and body poses (track frame): one trial, or a session."""
    if scheduler is None:
        _start_workers(jobs, trials=not videos)
    from gaptrack.calibration import read_calibration
    from gaptrack.calibration.calibrate import read_mirrored
    from gaptrack.config import load_config
    from gaptrack.io.atomic import check_writable
    from gaptrack.kinematics.classify import gap_length_warning
    from gaptrack.reconstruct.run import reconstruct_trial
    from gaptrack.session import reconstruct_session, write_trial

    cfg = load_config(config)
    bar, update = _progress_bar("detecting")
    if not videos:
        task = bar.task_ids[0]

        def trial_progress(done: int, total: int, frames: int, _frames_total: int | None,
                           trial: str) -> None:
            bar.update(task, description=f"reconstructing {trial} ({frames} frames)",
                       completed=done, total=total)

        with bar:
            statuses = reconstruct_session(cfg, output, calibration=calibration, force=force,
                                           jobs=jobs, scheduler=scheduler,
                                           progress=trial_progress, recording=recording)
        colours = {"ok": typer.colors.GREEN, "rejected": typer.colors.YELLOW}
        for st in statuses:
            detail = "; ".join(filter(None, [st.outcome, st.reason, *st.warnings]))
            typer.secho(f"{st.trial}: {st.status}" + (f" ({detail})" if detail else ""),
                        fg=colours.get(st.status, typer.colors.RED))
        failed = sum(st.status == "error" for st in statuses)
        typer.echo(f"{len(statuses) - failed} of {len(statuses)} trials reconstructed "
                   f"({sum(st.status == 'rejected' for st in statuses)} rejected), "
                   f"{failed} failed -> {output} (session.parquet, run.log)")
        if failed:
            raise typer.Exit(1)
        return
    if calibration is None:
        raise typer.BadParameter("give --calibration for a single trial's videos")
    names = ["detections.parquet", "poses.parquet", "body.parquet", "segments.parquet"]
    if gap_length_m is not None:
        names += ["kinematics.parquet", "trial.parquet"]
    for name in names + (["recording.rrd"] if recording else []):
        check_writable(output / name, force=force)
    cameras = read_calibration(calibration)
    cfg = cfg.for_calibration(read_mirrored(calibration))
    gap_warning = "" if gap_length_m is None else gap_length_warning(
        gap_length_m, cfg.body.template.length_m)
    if gap_warning:  # before the long work
        typer.secho(f"warning: {gap_warning}", err=True, fg=typer.colors.YELLOW)
    with bar:
        result = reconstruct_trial(videos, cameras, cfg, jobs=jobs, progress=update,
                                   gap_length_m=gap_length_m, trial_name=output.name)
    for warning in result.warnings:
        typer.secho(f"warning: {warning}", err=True, fg=typer.colors.YELLOW)
    write_trial(result, output, force=force)
    if recording:
        from dataclasses import replace

        from gaptrack.tags.run import camera_name
        from gaptrack.viz import write_recording

        write_recording(output / "recording.rrd", cameras=cameras,
                        config=replace(cfg.for_individual(result.individual)
                                       if result.individual else cfg,
                                       frame_offsets=result.frame_offsets),
                        videos={camera_name(v): v for v in videos}, result=result,
                        trial_name=output.name, gap_length_m=gap_length_m)
    seen = int((result.body.n_cameras > 0).sum())
    typer.echo(f"{len(result.detections)} detections; body seen in {seen} of "
               f"{len(result.body)} frames -> {output}")


@app.command()
@reports_errors
def validate(
    images: Annotated[
        list[Path] | None, typer.Argument(help="One image of the object per camera (stem).")
    ] = None,
    calibration: Annotated[Path | None, typer.Option(help="calibration.parquet")] = None,
    object_: Annotated[
        str, typer.Option("--object", help="Tags at designed poses (TOML) or shipped name.")
    ] = "accuracy-object",
    simulate: Annotated[
        bool, typer.Option(help="Run the check in the studio (renders grid and object).")
    ] = False,
    preset: Annotated[str, typer.Option(help="Studio preset for --simulate.")] = "animal",
    placements: Annotated[int, typer.Option(help="Object placements for --simulate.")] = 5,
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="Write the per-tag errors (.csv).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the output.")] = False,
) -> None:
    """The paper's BEEtag accuracy check: measured vs designed tag poses, error s.d."""
    import json

    from gaptrack.calibration import load_object, read_calibration
    from gaptrack.io.atomic import check_writable, write_atomic
    from gaptrack.reconstruct.validate import simulate_validation, validate_object

    if output is not None:
        check_writable(output, force=force)
    if simulate:
        result, _ = simulate_validation(preset, placements=placements)
    else:
        if not images or calibration is None:
            raise typer.BadParameter("give the object's images and --calibration, or --simulate")
        result = validate_object(load_object(object_), [{p.stem: p for p in images}],
                                 read_calibration(calibration))
    if output is not None:
        write_atomic(output, lambda p: result.errors.to_csv(p, index=False), force=force)
    summary = result.summary()
    if as_json:
        typer.echo(json.dumps(summary))
        return
    typer.echo(f"{summary['n_tags']} tags measured ({summary['missing']} missing): "
               f"s.d. of position error {summary['sd_position_mm']:.3f} mm, of orientation "
               f"error {summary['sd_angle_deg']:.3f} deg (paper: 1.2 mm, 1.1 deg)")
    for name, value in summary["sd_per_axis"].items():
        typer.echo(f"  s.d. {name}: {value:.3f}")


track_app = typer.Typer(help="Where the track lies in the calibration frame.",
                        no_args_is_help=True)
app.add_typer(track_app, name="track")


@track_app.command("locate")
@reports_errors
def track_locate(
    config: Annotated[
        Path | None, typer.Option(help="Session config with \\[\\[track.markers]] (markers).")
    ] = None,
    trial: Annotated[
        str | None, typer.Option(help="Find the markers in this trial's first frames.")
    ] = None,
    images: Annotated[
        list[Path] | None,
        typer.Option(help="Find the markers in these images, one per camera (camera = stem); "
                          "repeat the option."),
    ] = None,
    points: Annotated[
        Path | None, typer.Option(help="Digitised edge corners instead (CSV name,x,y,z).")
    ] = None,
    calibration: Annotated[
        Path | None,
        typer.Option(help="calibration.parquet (default: calibrate from the config's images)."),
    ] = None,
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="Write the \\[track] table (TOML).")
    ] = None,
    level_tolerance_mm: Annotated[
        float, typer.Option(help="Warn when the surfaces' heights differ by more.")] = 1.0,
    tilt_tolerance_deg: Annotated[
        float, typer.Option(help="Warn when the surface is tilted by more.")] = 0.5,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the output.")] = False,
) -> None:
    """Measure the track's origin, yaw and tilt from markers or digitised edge points."""
    import json
    import math

    from gaptrack.config import load_config
    from gaptrack.io.atomic import check_writable, write_atomic
    from gaptrack.reconstruct.locate import (
        locate_from_points,
        locate_session,
        read_edge_points,
    )

    if (points is None) == (config is None):
        raise typer.BadParameter("give --config (markers) or --points (edge corners)")
    if points is not None and (trial is not None or images):
        raise typer.BadParameter("--trial and --images find markers: give them with --config")
    if output is not None:
        check_writable(output, force=force)
    tolerances = {"level_tolerance_m": level_tolerance_mm / 1e3,
                  "tilt_tolerance": math.radians(tilt_tolerance_deg)}
    if points is not None:
        location = locate_from_points(read_edge_points(points), **tolerances)
        source = f"the edge points in {points}"
    else:
        location, source = locate_session(load_config(config), trial=trial,
                                          images=images or (), calibration=calibration,
                                          **tolerances)
    s = location.summary()
    if as_json:
        typer.echo(json.dumps({**s, "residuals": location.residuals.to_dict("records")}))
    else:
        typer.echo(f"track located from {source}:")
        typer.echo("  origin_m = [{:.6f}, {:.6f}, {:.6f}], yaw_deg = {:.4f}".format(
            *s["origin_m"], s["yaw_deg"]))
        typer.echo(f"  tilt {s['tilt_deg']:.3f} deg (slope along x {s['slope_x_deg']:.3f}, "
                   f"across {s['slope_y_deg']:.3f}), plane RMS {s['plane_rms_mm']:.3f} mm")
        typer.echo(f"  far surface {s['height_difference_mm']:.3f} mm above the near one, "
                   f"gap length {s['gap_length_m']:.4f} m")
        typer.echo(location.residuals.to_string(index=False, float_format="%.3f"))
    for warning in location.warnings:
        typer.secho(f"warning: {warning}", err=True, fg=typer.colors.YELLOW)
    if output is not None:
        write_atomic(output, lambda p: p.write_text(location.to_toml(source)), force=force)
        typer.echo(f"wrote {output} (use it with [track] located = \"{output.name}\")",
                   err=as_json)


template_app = typer.Typer(help="The paper's gap-traversal template (section 3.3).",
                           invoke_without_command=True)
app.add_typer(template_app, name="template")
_BODY_HELP = "animal, robot or tailed-robot."
_FALL_HELP = "paper (free fall from rest) or keep-velocity."


@template_app.callback()
@reports_errors
def template(
    ctx: typer.Context,
    body: Annotated[str, typer.Option(help=_BODY_HELP)] = "animal",
    v0: Annotated[float | None, typer.Option("--v0", help="Approach speed, m/s.")] = None,
    beta0: Annotated[float, typer.Option("--beta0", help="Initial pitch, deg.")] = 0.0,
    omega0: Annotated[float, typer.Option("--omega0", help="Initial pitch rate, deg/s.")] = 0.0,
    theta0: Annotated[float, typer.Option("--theta0", help="Angle of incidence, deg.")] = 0.0,
    fall: Annotated[str, typer.Option(help=_FALL_HELP)] = "paper",
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Maximal traversable gap length d for one set of initial conditions."""
    import json
    import math

    from gaptrack.template import case_summary

    if ctx.invoked_subcommand is not None:
        return
    if v0 is None:
        raise typer.BadParameter("give --v0 (m/s), or use `gaptrack template sweep`")
    result = case_summary(body, v0, math.radians(beta0), math.radians(omega0),
                          math.radians(theta0), fall=fall)
    if as_json:
        typer.echo(json.dumps(result))
        return
    typer.echo(f"d = {result['d_m']:.4f} m = {result['d_bl']:.3f} body lengths "
               f"(Fr {result['fr']:.2f}, head at the surface after {result['t_fall_s']:.4f} s)")


@template_app.command("sweep")
@reports_errors
def template_sweep(
    output: Annotated[Path, typer.Option("-o", "--output", help="Figure .png or .pdf.")],
    body: Annotated[str, typer.Option(help=_BODY_HELP)] = "animal",
    table: Annotated[Path | None, typer.Option(help="Also write the grid as CSV.")] = None,
    theta0: Annotated[float, typer.Option("--theta0", help="Angle of incidence, deg.")] = 0.0,
    fall: Annotated[str, typer.Option(help=_FALL_HELP)] = "paper",
    jobs: Annotated[int, typer.Option(help="Worker processes.")] = 1,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the outputs.")] = False,
) -> None:
    """The paper's figure-6 grids: d over Froude number, initial pitch and pitch rate."""
    import math

    from gaptrack.io.atomic import check_writable, write_atomic
    from gaptrack.template import froude_grid, plot_sweep

    check_writable(output, force=force)
    if table is not None:
        check_writable(table, force=force)
    result = froude_grid(body, theta0=math.radians(theta0), fall=fall, jobs=jobs)
    plot_sweep(result, output, force=force)
    if table is not None:
        write_atomic(table, lambda p: result.to_frame().to_csv(p, index=False), force=force)
    typer.echo(f"{result.d.size} initial conditions -> {output}")


@app.command()
@reports_errors
def summarize(
    outputs: Annotated[list[Path], typer.Argument(help="Reconstruction output folders.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Report folder.")],
    config: Annotated[Path, typer.Option(
        help="Config with the bodies: each individual's template (figure 6); its [body] "
             "length converts gaps of older trial tables without gap_length_bl.")],
    force: Annotated[bool, typer.Option("--force", help="Overwrite the report.")] = False,
    overrides: Annotated[Path | None, typer.Option(
        help="CSV trial,outcome,rejected,reason of manual decisions, applied first.")] = None,
) -> None:
    """Traversal probability per gap (and condition), regression, ANOVAs, t-tests, figures."""
    from gaptrack.config import load_config
    from gaptrack.stats.report import summarize as run

    cfg = load_config(config)
    result = run(outputs, output, body_length_m=cfg.body.template.length_m, force=force,
                 config=cfg, overrides=overrides)
    typer.echo(f"{result['accepted']} of {result['trials']} trials accepted "
               f"({result['overrides']} overridden); {result['tests_run']} tests run; "
               f"regression: {result['regression']}; report in {output}")


@app.command()
@reports_errors
def export(
    outputs: Annotated[list[Path], typer.Argument(help="Reconstruction output folders.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder for the tables.")],
    fmt: Annotated[str, typer.Option("--format", help="csv, parquet or xlsx.")] = "csv",
    force: Annotated[bool, typer.Option("--force", help="Overwrite the tables.")] = False,
) -> None:
    """Export the trial and kinematic tables (units in the column names)."""
    from gaptrack.stats.report import export as run

    for path in run(outputs, output, fmt=fmt, force=force):
        typer.echo(f"wrote {path}")


@app.command()
@reports_errors
def view(
    out: Annotated[Path, typer.Argument(help="Output folder or .rrd file.")],
    web: Annotated[bool, typer.Option("--web", help="Serve the web viewer on localhost.")] = (
        False),
    port: Annotated[int, typer.Option(help="Web viewer port.")] = 9090,
) -> None:
    """Open a trial's (or a session's) rerun recording in the viewer."""
    from gaptrack.viz import find_recordings
    from gaptrack.viz import view as open_viewer

    raise typer.Exit(open_viewer(find_recordings(out), web=web, port=port))
