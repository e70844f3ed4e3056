"""``scatterdet bench``: speed, memory and scaling of the pipeline, side by side in one run.

Modules: ``measure`` (timing statistics, peak-memory probes, machine info), ``flops`` (FLOPs
counted from an ONNX graph, GEMM peak arithmetic), ``child`` (the measurements that need a
fresh process: peak memory, threads fixed before numpy loads), one module per group of
report sections (``stages``, ``dense``, ``scaling``, ``kernels``, ``roofline``,
``service``), ``report`` (report.md, report.json, plots and targets) and ``run`` (the
sections in order). ``docs/BENCH.md`` describes each section and its method.

Torch-free at import; torch, onnx, matplotlib and httpx are imported only where a section
needs them, and a section without them says so in its rows.
"""
