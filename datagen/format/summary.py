"""What a dataset holds, for `datagen info`: counts per object, visibility, image sizes. Reads labels only (no image
decode), so it is fast on large datasets; the dict is JSON-serialisable for `datagen info --json`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.format.shards import DatasetReader, FrameLabels, planned_shards

VISIBILITY_BINS = 10
_BAR_WIDTH = 40


def dataset_summary(root: Path, *, verify_checksums: bool = True) -> dict:
    """Frames, sequences, instances (in all and per object name), visibility histogram and image sizes of `root`."""
    with DatasetReader(Path(root), verify_checksums=verify_checksums) as reader:
        labels = FrameLabels.concatenate([reader.shard_labels(k) for k in range(len(reader.shards))])
        attributes = [reader.shard_attributes(k) for k in range(len(reader.shards))]
        objects = reader.objects
        per_object = {
            name: int(np.count_nonzero(labels.obj_id == obj_id))
            for obj_id, name in zip(objects.obj_ids.tolist(), objects.names, strict=True)
        }
        counts, edges = np.histogram(labels.visib_fract, bins=VISIBILITY_BINS, range=(0.0, 1.0))
        sizes, size_frames = np.unique(reader.image_sizes, axis=0, return_counts=True)
        frames = len(reader)
        total_bytes = sum(record.bytes for record in reader.shards)
        return {
            "root": str(root),
            "shards": len(reader.shards),
            "planned_shards": planned_shards(root),  # None: the manifest records no plan
            "bytes": total_bytes,
            "bytes_per_frame": total_bytes / frames if frames else 0.0,
            "frames": frames,
            "sequences": int(len(np.unique(reader.scene_ids))),
            "instances": len(labels),
            "instances_per_frame": len(labels) / frames if frames else 0.0,
            "instances_per_object": per_object,
            "visibility_histogram": {"bin_edges": edges.tolist(), "counts": counts.tolist()},
            "image_sizes": [
                {"height": int(h), "width": int(w), "frames": int(n)}
                for (h, w), n in zip(sizes.tolist(), size_frames.tolist(), strict=True)
            ],
            "sources": sorted({str(a["source"]) for a in attributes}),
            "image_encodings": sorted({str(a["image_encoding"]) for a in attributes}),
        }


def format_summary(summary: dict) -> str:
    """The summary as aligned text lines, with bar charts for objects and visibility."""
    sizes = ", ".join(f"{s['width']} x {s['height']} px ({s['frames']} frames)" for s in summary["image_sizes"])
    planned = summary["planned_shards"]
    of_planned = "" if planned is None else f" of {planned} planned"
    lines = [
        f"dataset     {summary['root']}",
        f"shards      {summary['shards']}{of_planned} ({summary['bytes'] / 1e6:.1f} MB, "
        f"{summary['bytes_per_frame'] / 1e3:.1f} KB per frame)",
        f"frames      {summary['frames']} in {summary['sequences']} sequences",
        f"instances   {summary['instances']} ({summary['instances_per_frame']:.2f} per frame)",
        f"image size  {sizes}",
        f"source      {', '.join(summary['sources'])} ({', '.join(summary['image_encodings'])} images)",
        "",
        "instances per object:",
    ]
    per_object = summary["instances_per_object"]
    name_width = max((len(name) for name in per_object), default=0)
    lines += _bars([(name.ljust(name_width), count) for name, count in per_object.items()])
    histogram = summary["visibility_histogram"]
    edges = histogram["bin_edges"]
    lines += ["", "visible fraction:"]
    bins = zip(edges[:-1], edges[1:], histogram["counts"], strict=True)
    lines += _bars([(f"{lo:.1f}-{hi:.1f}", n) for lo, hi, n in bins])
    return "\n".join(lines)


def _bars(rows: list[tuple[str, int]]) -> list[str]:
    largest = max((count for _, count in rows), default=0)
    count_width = len(str(largest))
    lines = []
    for label, count in rows:
        bar = "#" * round(_BAR_WIDTH * count / largest) if largest else ""
        lines.append(f"  {label}  {str(count).rjust(count_width)}  {bar}".rstrip())
    return lines
