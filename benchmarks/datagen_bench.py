"""Datagen throughput on real YCB-V objects: bare color render vs a fully labeled, encoded, written frame.

    python benchmarks/datagen_bench.py [--frames 500] [--backend egl] [--feature-frames 8]
                                       [--contact-sheet docs/figures/datagen_scenes.png]

Prints medians (ms) of a bare color render of the scene (same lights, shadows, tone mapping and anti-aliasing), of
one labeled frame (render + the silhouette code pass + labels + JPEG encode + ShardWriter.add) and of its floor (a
bare render + one silhouette code pass + one JPEG encode, each timed alone), measured interleaved frame by frame,
the ratios labeled / bare (goal <= 2) and labeled / floor, frames/s, bytes per frame in the shard, the resident-memory
growth over the run (goal < 100 MB), and the clipped-pixel fraction of the frames next to the real YCB-V frame 48/1.
Then the cost of each image-formation feature on its own: color renders of one scene with every feature off, with
one feature on, and with the default (all on), interleaved. `--contact-sheet` writes the first frame of each
sequence next to the real frame.
Then the cost of building a scene with and without physics settling (median wall and CPU ms) against rendering
its sequence (goal <= 10 %).

    python benchmarks/datagen_bench.py --rss-sequences 500 [--rss-frames 4] [--backend egl]

instead measures memory over many sequences: it runs `datagen generate` itself (the CLI, default settings, 640 x 480,
all the objects of --models-dir, a few frames per sequence so that many scenes are built and freed, shards of 10
sequences, one process: a worker of `--workers N` runs the same `write_shard` per shard) and samples its resident
memory every 0.5 s against the sequences committed so far. It prints RSS every 50 sequences, then the
medians over the first and the last tenth of the sequences, their difference (goal < 50 MB over 500 sequences) and
the largest sample.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from datagen.format.camera import Camera
from datagen.format.codecs import clipped_fraction, encode_image, write_image
from datagen.format.shards import ShardWriter, init_dataset
from datagen.format.shards.manifest import completed_shards
from datagen.objects import load_bop_models
from datagen.preview import tile
from datagen.rendering.renderer import RenderConfig, Renderer
from datagen.scenes.config import SceneConfig
from datagen.scenes.sampling import prepare_objects, sample_scene
from datagen.scenes.trajectory import camera_trajectory
from datagen.sequence import render_sequence, sequence_rng

SHARED = Path(__file__).resolve().parents[2] / "shared" / "ycbv"
DEFAULT_MODELS = SHARED / "models_bop_textured"
REAL_FRAME = SHARED / "test_sample" / "000048" / "rgb" / "000001.png"
OBJ_IDS = (1, 2, 5, 10, 14, 15)
# Each image-formation feature alone (on top of all off), then the default with all of them.
ALL_OFF = RenderConfig(shadows=False, tone_mapping="clip", antialias="none")
FEATURES = {
    "all off": ALL_OFF,
    "+ shadows": ALL_OFF.model_copy(update={"shadows": True}),
    "+ filmic tone mapping": ALL_OFF.model_copy(update={"tone_mapping": "filmic"}),
    "+ edge anti-aliasing": ALL_OFF.model_copy(update={"antialias": "edge"}),
    "+ 2x supersampling": ALL_OFF.model_copy(update={"antialias": "ssaa2"}),
    "+ pyrender 4x MSAA": ALL_OFF,  # the same renderer with pyrender's own multisampled framebuffer (see msaa_renderer)
    "default (all on)": RenderConfig(),
}
CELL = (208, 156)  # contact-sheet cell (width, height): 6 cells stay under 300 kB as PNG
RSS_PRINT_EVERY = 50  # sequences


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of process `pid` (this one by default; 0 once it is gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0.0
    return next((int(line.split()[1]) / 1024.0 for line in status.splitlines() if line.startswith("VmRSS:")), 0.0)


def sequence_poses(objects, config, scene_id: int, n_frames: int) -> np.ndarray:
    """The camera poses render_sequence will use for (seed 0, scene_id): the same RNG draws in the same order."""
    rng = sequence_rng(0, scene_id)
    scene = sample_scene(objects, config, rng, balance=(0, scene_id))
    return camera_trajectory(scene, config, n_frames, rng)


def run(objects, config, renderer, frames: int, sequence_length: int, out_dir: Path) -> dict:
    """Labeled frames written to a shard, each followed by a bare color render of the same view.

    Interleaving the two measurements exposes them to the same machine load (the CPU is shared).
    """
    init_dataset(out_dir, {"benchmark": True})
    bare, labeled, floor, instances, rss, clipped, firsts = [], [], [], 0, [], [], []
    with ShardWriter(out_dir, 0, objects=objects.meta(), source="generated", seed=0, config={}) as writer:
        scene_id = 0
        while len(labeled) < frames:
            n = min(sequence_length, frames - len(labeled))
            poses = sequence_poses(objects, config, scene_id, n)
            sequence = render_sequence(objects, config, renderer, 0, scene_id, n)
            for i, pose in enumerate(poses):
                start = time.perf_counter()
                frame = next(sequence)
                writer.add(frame)
                labeled.append((time.perf_counter() - start) * 1000.0)
                clipped.append(clipped_fraction(frame.image))
                if i == 0:
                    firsts.append(frame.image)
                start = time.perf_counter()
                color, _ = renderer.render_color(pose)
                bare.append((time.perf_counter() - start) * 1000.0)
                start = time.perf_counter()
                renderer.render_silhouettes(pose)
                encode_image(color)
                floor.append(bare[-1] + (time.perf_counter() - start) * 1000.0)
                instances += len(frame.labels)
                rss.append(rss_mb())
            scene_id += 1
        record = writer.commit()
    return {
        "bare": bare,
        "labeled": labeled,
        "floor": floor,
        "instances": instances,
        "rss": rss,
        "bytes": record.bytes,
        "sequences": scene_id,
        "clipped": clipped,
        "firsts": firsts,
    }


def msaa_renderer(renderer: Renderer) -> Renderer:
    """For comparison only: the renderer drawing into pyrender's own 4x multisampled framebuffer (labels unusable)."""
    offscreen = renderer._offscreen
    cache = offscreen._renderer._program_cache
    offscreen._platform.make_current()
    offscreen._renderer = renderer._pyrender.renderer.Renderer(renderer.camera.width, renderer.camera.height)
    offscreen._renderer._program_cache = cache
    offscreen._platform.make_uncurrent()
    return renderer


def feature_costs(objects, config, camera, backend: str, frames: int) -> dict[str, float]:
    """Median color-render ms of one scene per image-formation setting, the settings interleaved frame by frame."""
    rng = sequence_rng(0, 0)
    scene = sample_scene(objects, config, rng)
    poses = camera_trajectory(scene, config, frames + 1, rng)
    renderers = {}
    for name, render_config in FEATURES.items():
        renderer = Renderer(camera, backend=backend, config=render_config)
        renderers[name] = msaa_renderer(renderer) if "MSAA" in name else renderer
        renderers[name].set_scene(scene)
        renderers[name].render_color(poses[0])  # shaders compiled, shadow maps drawn: not timed
    times: dict[str, list[float]] = {name: [] for name in renderers}
    for pose in poses[1:]:
        for name, renderer in renderers.items():
            start = time.perf_counter()
            renderer.render_color(pose)
            times[name].append((time.perf_counter() - start) * 1000.0)
    for renderer in renderers.values():
        renderer.close()
    return {name: float(np.median(t)) for name, t in times.items()}


def contact_sheet(firsts: list[np.ndarray], out: Path) -> Path:
    """The real frame 48/1 then the first frames of up to 5 synthetic sequences, captioned, 3 columns."""
    real = cv2.imread(str(REAL_FRAME))[..., ::-1]
    cells = []
    synthetic = [(f"synthetic {k}", im) for k, im in enumerate(firsts[:5])]
    for caption, image in [("real YCB-V test 48/1", real), *synthetic]:
        cell = cv2.resize(np.ascontiguousarray(image), CELL, interpolation=cv2.INTER_AREA)
        cv2.putText(cell, caption, (4, CELL[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(cell, caption, (4, CELL[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cells.append(cell)
    # Palette-quantized (256 colours, dithered): a photographic sheet as full-colour PNG is over 300 kB.
    quantized = Image.fromarray(tile(cells, 3)).quantize(256, method=Image.Quantize.MEDIANCUT)
    return write_image(out, np.asarray(quantized.convert("RGB")))


def scene_build_ms(objects, config, scenes: int) -> dict:
    """Median wall and CPU ms of sample_scene with physics on and off over the same scene ids (caches warm)."""
    result = {}
    for physics in (True, False):
        scene_config = config.model_copy(update={"physics": config.physics.model_copy(update={"enabled": physics})})
        wall, cpu = [], []
        for scene_id in range(scenes):
            start, start_cpu = time.perf_counter(), time.process_time()
            sample_scene(objects, scene_config, sequence_rng(0, scene_id), balance=(0, scene_id))
            wall.append((time.perf_counter() - start) * 1000.0)
            cpu.append((time.process_time() - start_cpu) * 1000.0)
        result[physics] = (float(np.median(wall)), float(np.median(cpu)))
    return result


def rss_over_sequences(models_dir: Path, backend: str, sequences: int, frames: int) -> list[tuple]:
    """(sequences committed, RSS MB) sampled every 0.5 s while `datagen generate` runs, printed every
    RSS_PRINT_EVERY sequences."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "data"
        command = [sys.executable, "-m", "datagen.cli", "generate", "--objects", str(models_dir),
                   "--sequences", str(sequences), "--frames-per-sequence", str(frames), "--sequences-per-shard", "10",
                   "--backend", backend, "--no-progress", str(out)]  # fmt: skip
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL)
        samples, printed = [], 0
        while proc.poll() is None:
            time.sleep(0.5)
            done = _committed_sequences(out, frames)
            rss = rss_mb(proc.pid)
            if done and rss:
                samples.append((done, rss))
                if done >= printed + RSS_PRINT_EVERY or printed == 0:
                    printed = done
                    print(f"sequences {done:5d}  RSS {rss:7.1f} MB", flush=True)
        if proc.returncode != 0:
            raise SystemExit(f"datagen generate exited {proc.returncode}")
    return samples


def rss_growth(samples: list[tuple[int, float]], sequences: int) -> tuple[float, float, float]:
    """(median RSS while the first tenth of the sequences were committed, median over the last tenth, largest):
    medians, as RSS swings by tens of MB within a scene."""
    tenth = max(1, sequences // 10)
    first = [mb for done, mb in samples if done <= samples[0][0] + tenth]
    last = [mb for done, mb in samples if done >= samples[-1][0] - tenth]
    return float(np.median(first)), float(np.median(last)), max(mb for _, mb in samples)


def _committed_sequences(out: Path, frames: int) -> int:
    """Sequences in the shards committed so far (0 while the manifest is not written yet)."""
    try:
        return sum(record.frames for record in completed_shards(out).values()) // frames
    except (OSError, ValueError):
        return 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--frames", type=int, default=500, help="labeled frames to render (memory is tracked over them)"
    )
    parser.add_argument("--sequence-length", type=int, default=50, help="frames per sequence (a new scene after each)")
    parser.add_argument("--backend", default="egl", choices=["egl", "osmesa"])
    parser.add_argument("--models-dir", type=Path, default=DEFAULT_MODELS)
    parser.add_argument("--feature-frames", type=int, default=8, help="frames per image-formation setting (0: skip)")
    parser.add_argument("--contact-sheet", type=Path, help="write the first frame of each sequence + the real frame")
    parser.add_argument("--scenes", type=int, default=20, help="scenes built to time scene building and physics")
    parser.add_argument("--rss-sequences", type=int, help="instead: RSS over this many sequences (the memory mode)")
    parser.add_argument("--rss-frames", type=int, default=4, help="frames per sequence in the memory mode")
    args = parser.parse_args()

    if args.rss_sequences:
        print(f"datagen generate: all objects  {args.rss_frames} frames/sequence  backend {args.backend}")
        start = time.perf_counter()
        samples = rss_over_sequences(args.models_dir, args.backend, args.rss_sequences, args.rss_frames)
        start_mb, end_mb, peak_mb = rss_growth(samples, args.rss_sequences)
        print(f"RSS                   {start_mb:7.1f} MB over the first tenth of the sequences, {end_mb:.1f} MB "
              f"over the last, {peak_mb:.1f} MB at most (medians of the 0.5 s samples)")  # fmt: skip
        print(f"RSS growth            {end_mb - start_mb:+7.1f} MB over {args.rss_sequences} sequences (goal < 50 MB)")
        print(f"wall                  {time.perf_counter() - start:7.0f} s")
        print(f"load average          {' '.join(f'{v:.1f}' for v in os.getloadavg())} (1, 5, 15 min)")
        return

    objects = load_bop_models(args.models_dir, OBJ_IDS)
    config = SceneConfig(objects_per_scene=(len(OBJ_IDS), len(OBJ_IDS)))
    camera = Camera()
    prepare_objects(objects, config)  # the per-object cache (stable poses, convex decompositions), once
    build = scene_build_ms(objects, config, args.scenes)
    with Renderer(camera, backend=args.backend) as renderer, tempfile.TemporaryDirectory() as tmp:
        result = run(objects, config, renderer, args.frames, args.sequence_length, Path(tmp))
    bare_ms, labeled_ms = float(np.median(result["bare"][3:])), float(np.median(result["labeled"][3:]))
    floor_ms = float(np.median(result["floor"][3:]))
    n = len(result["labeled"])
    warm = min(10, n - 1)  # after the first frames: buffers, shaders and caches exist
    growth = result["rss"][-1] - result["rss"][warm]
    print(f"objects {list(OBJ_IDS)}  {camera.width}x{camera.height}  backend {args.backend}")
    print(f"bare color render     median {bare_ms:7.1f} ms  ({n} frames)")
    print(f"labeled frame         median {labeled_ms:7.1f} ms  ({n} frames, {result['sequences']} sequences)")
    print(f"floor                 median {floor_ms:7.1f} ms  (bare + one silhouette code pass + one JPEG encode)")
    print(f"ratio labeled / bare  {labeled_ms / bare_ms:7.2f}  (goal <= 2.0)")
    print(f"ratio labeled / floor {labeled_ms / floor_ms:7.2f}")
    per_frame = result["instances"] / n
    print(f"throughput            {1000.0 / labeled_ms:7.2f} frames/s (median), {per_frame:.1f} instances/frame")
    print(f"shard bytes / frame   {result['bytes'] / n:9.0f}")
    print(f"RSS growth            {growth:7.1f} MB over frames {warm}..{n - 1} (goal < 100 MB)")
    print(f"RSS final             {result['rss'][-1]:7.0f} MB")
    real = clipped_fraction(cv2.imread(str(REAL_FRAME))[..., ::-1])
    clipped = np.asarray(result["clipped"])
    print(f"clipped pixels        median {np.median(clipped):.3f}, mean {clipped.mean():.3f}, "
          f"max {clipped.max():.3f} (real frame 48/1: {real:.3f})")  # fmt: skip
    print(f"load average          {' '.join(f'{v:.1f}' for v in os.getloadavg())} (1, 5, 15 min)", flush=True)
    if args.contact_sheet:
        print(f"contact sheet         {contact_sheet(result['firsts'], args.contact_sheet)}", flush=True)
    if args.feature_frames > 0:
        costs = feature_costs(objects, config, camera, args.backend, args.feature_frames)
        for name, ms in costs.items():
            print(f"{name:24s} median {ms:7.1f} ms  ({ms / costs['all off']:.2f}x all off)")
        print(f"load average          {' '.join(f'{v:.1f}' for v in os.getloadavg())} (1, 5, 15 min)")
    (wall_on, cpu_on), (wall_off, cpu_off) = build[True], build[False]
    sequence_ms = labeled_ms * args.sequence_length
    print(f"scene build, physics  median {wall_on:7.1f} ms wall, {cpu_on:7.1f} ms CPU  ({args.scenes} scenes)")
    print(f"scene build, no phys. median {wall_off:7.1f} ms wall, {cpu_off:7.1f} ms CPU")
    print(f"physics settling      {wall_on - wall_off:7.1f} ms wall, {cpu_on - cpu_off:7.1f} ms CPU per scene")
    print(f"build / {args.sequence_length}-frame render {wall_on / sequence_ms:7.3f}  (goal <= 0.10)")


if __name__ == "__main__":
    main()
