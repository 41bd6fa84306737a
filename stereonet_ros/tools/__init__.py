"""Console tools beside the product: the commands table every console script enters through
(``commands``: extras named instead of tracebacks), the benchmarks behind `stereonet_bench <what>`
(``bench/``: its ``__init__`` dispatches to one module each, ``bench/<what>.py``), ONNX export, the demo (the main job),
the GPU check and what they share. They may import any layer; no layer imports them."""
