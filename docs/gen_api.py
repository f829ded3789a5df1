"""Regenerate docs/api.md from the docstrings: ``python docs/gen_api.py``."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

MODULES = {
    "pcground": ["as_cloud", "Cloud", "segment_ground", "make_segmenter", "list_methods",
                 "get_method", "register_method", "default_method", "clear_segmenter_cache",
                 "GroundResult", "GroundSegmenter", "get_sensor", "custom_sensor",
                 "list_sensors", "SensorProfile"],
    "pcground.registry": ["method_parameters", "applicable_params"],
    "pcground.datasets": ["Dataset", "FrameRef", "Sample", "Outputs", "find_gt", "gt_files"],
    "pcground.io": ["read_cloud", "write_cloud", "find_frames", "frame_stem", "detect",
                    "read_ground_truth", "read_kitti_bin",
                    "write_kitti_bin", "read_nuscenes_bin", "read_label", "write_label",
                    "read_ann", "write_ann", "read_pcd", "write_pcd", "read_ply", "write_ply",
                    "read_npy", "read_labels", "write_labels", "FormatError"],
    "pcground.io.sources": ["open_source", "VelodynePcapSource", "OusterPcapSource"],
    "pcground.io.bags": ["BagSource", "pointcloud2_to_array", "array_to_pointcloud2",
                         "write_split_bag"],
    "pcground.labels": ["semantickitti_gt", "to_semantickitti_label"],
    "pcground.limits": ["check"],
    "pcground.rings": ["rings_of", "with_rings", "estimate_rings", "elevation_deg"],
    "pcground.autodetect": ["detect_setup", "SensorSetup", "SetupTracker", "DetectionError"],
    "pcground.geometry": ["rotation_rpy", "horizontal_range", "within_range"],
    "pcground.encoding": ["encode", "encode_batch", "backproject", "RangeImage"],
    "pcground.cnn.inference": ["Engine", "OnnxEngine", "encode_frame", "ground_scores",
                               "ground_bins", "export_onnx", "refine_scores", "refine_bins",
                               "steep_bins",
                               "resolve_precision", "choose_precision"],
    "pcground.cnn.quant": ["calibrate", "QuantizedNet", "quantized_net", "calibration_path",
                           "load_calibration", "write_calibration", "check_calibration"],
    "pcground.cnn.segmenter": ["calibrate_weights"],
    "pcground.cnn.caffe": ["load_caffemodel", "read_caffemodel", "CaffeLayer"],
    "pcground.cnn.train": ["train", "TrainConfig", "load_frames", "simulated_frames"],
    "pcground.runtime": ["cpu_info", "CpuInfo", "available_cores", "free_cores",
                         "ThreadPolicy"],
    "pcground.evaluation": ["evaluate", "Metrics", "Accumulator", "pr_curve",
                            "precision_at_recall", "recall_at_precision", "best_f"],
    "pcground.reporting": ["write_config", "format_table", "write_table", "Column"],
    "pcground.compare": ["compare"],
    "pcground.autolabel": ["AutoLabeler", "AutoLabelConfig", "label_dataset"],
    "pcground.sim": ["scan", "Mount", "make_scene", "write_dataset", "to_semantickitti"],
    "pcground.warmup": ["warmup", "compile_ahead"],
    "pcground.viz": ["plot_bev", "plot_pr", "plot_range_image", "plot_show", "render_open3d"],
}


def first_paragraph(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    return doc.split("\n\n")[0].replace("\n", " ")


def main() -> None:
    lines = ["# API reference", "",
             "Generated from the docstrings by `python docs/gen_api.py`; the docstrings have "
             "the parameters, shapes, dtypes and units.", ""]
    for mod_name, names in MODULES.items():
        mod = importlib.import_module(mod_name)
        lines += [f"## `{mod_name}`", "", first_paragraph(mod), ""]
        for name in names:
            obj = getattr(mod, name)
            try:
                sig = str(inspect.signature(obj)) if callable(obj) else ""
            except (TypeError, ValueError):
                sig = ""
            kind = "class " if inspect.isclass(obj) else ""
            lines += [f"### `{kind}{mod_name}.{name}{sig}`", "", first_paragraph(obj), ""]
    Path(__file__).with_name("api.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
