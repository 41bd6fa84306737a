"""What the node says about itself: the `~/status` JSON, the key-values of its `/diagnostics`
status and the status timer's log line, read from the node's parts (ros/node.py). No rclpy
here: the node publishes them."""

from __future__ import annotations

import statistics
from typing import Any


def status(node) -> dict[str, Any]:
    """The ~/status JSON. unmatched: images dropped without a partner, per side; missing: images
    that never arrived, per side (the publisher's sequence numbers, or gaps in the stamps);
    input_qos: each input's subscription."""
    predictor, speed = node.predictor, node.speed
    return {**node.stats.summary(), "unmatched_images": node.input.sync.unmatched_images,
            "unmatched": dict(node.input.sync.unmatched),
            "missing": dict(node.input.missing),
            "input_qos": node.input_qos(),
            "variant": predictor.config.variant_name, "device": str(predictor.device),
            "precision": predictor.precision, "precision_reason": speed.reason,
            "speed_advice": speed.advice, "first_frames_inference_ms": speed.first_frames_ms,
            "weights": predictor.metadata.get("path", ""), "weights_source": node.weights_source,
            "adapt_output_refused": node.adapt_output_refused, "adaptation": node.adaptation_status(),
            "inference_threads": node.threads.in_use if predictor.device.type == "cpu" else None,
            **guide_status(node)}


def guide_status(node) -> dict[str, Any]:
    """~/status's guide, hint_aware (the served checkpoint's refinements take the hints) and
    matcher_ms_median: the median over the frames of the status window that ran the matcher since
    the guide was last set (0.0 before the first), None while the guide is off."""
    guide = node.params["guide"]
    with node.stats.lock:
        times = list(node.stats.timings["matcher"])
    median = None if guide == "none" else statistics.median(times) * 1e3 if times else 0.0
    return {"guide": guide, "hint_aware": node.predictor.hint_aware, "matcher_ms_median": median,
            "matcher_failures": node.stats.matcher_failures}


def diagnostics_values(node, input_qos: dict[str, str]) -> dict[str, str]:
    """The key-values of the node's /diagnostics status, less the health monitor's own;
    input_qos: side -> the input subscription's QoS."""
    predictor = node.predictor
    frames = str(node.stats.frames)  # first: the matcher's times below hold those frames' at least
    guide = guide_status(node)
    return {"variant": predictor.config.variant_name, "device": str(predictor.device),
            "precision": predictor.precision, **node.speed.values(), "frames published": frames,
            "weights": f"{predictor.metadata.get('path', '')} ({node.weights_source})",
            "adaptation": node.online.summary(), "unmatched images": str(node.input.sync.unmatched_images),
            "guide": guide["guide"], "hint aware": str(guide["hint_aware"]).lower(),
            "matcher median ms": "off" if guide["matcher_ms_median"] is None else f"{guide['matcher_ms_median']:.1f}",
            **{f"input QoS {side}": text for side, text in input_qos.items()}}


def status_line(status: dict[str, Any]) -> str:
    """The status timer's log line."""
    guide = status.get("guide", "none")
    guided = f", guide {guide} (matcher {status['matcher_ms_median'] or 0.0:.0f} ms)" if guide != "none" else ""
    return (f"{status['fps']:.1f} fps, median: decode+checks {status['decode_ms_median']:.0f} ms, inference "
            f"{status['inference_ms_median']:.0f} ms{guided}, frame {status['frame_ms_median']:.0f} ms, "
            f"pair-to-publish {status['pipeline_ms_median']:.0f} ms, stamp-to-publish "
            f"{status['latency_ms_median']:.0f} ms; dropped {status['dropped_stale']} stale / "
            f"{status['unmatched_images']} unmatched, errors {status['errors'] or 'none'}")
