"""Console tools beside the product: benchmarks (``bench``, ``node_bench``, ``replay_bench``),
ONNX export, the demo (the main job) and what they share. They may import any layer; no layer
imports them."""
