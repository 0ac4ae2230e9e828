"""Does inductor still generate CUDA code for grt's eval forward?  Checked on a machine WITHOUT a GPU.

A development check, not a benchmark: it runs torch.compile's inductor backend over the eval
forward of the paper's network (narrow widths, so it is quick) for a CUDA device that is not
there, and reports how far compilation got.  It needs a CUDA build of torch (for example PyPI's
``torch==2.14.1``) with Triton, and grt built against that torch (no GPU is needed for the build:
``docs/install.md``, "the CUDA kernels against torch 2.14.1+cu130").

How: the inputs and weights are fake CUDA tensors (``FakeTensorMode``), the forward is traced to
an aten graph (``make_fx``) and handed to ``torch._inductor.compile_fx.compile_fx``.  The device
queries inductor makes are answered with an H100's properties, and Triton's driver is a stub
that names an sm_90 target.  Compilation then runs lowering, scheduling and the generation of
every kernel's source, and stops where the generated module looks for a GPU backend.  This
script counts that stop as success.  Any other exception is a failure: the stage and the
traceback are printed and the exit status is 1.

The stubs use inductor internals that change between torch releases.  A failure in the stubs
themselves, such as an AttributeError in this script, says nothing about grt.

    PYTHONPATH=SITE python benchmarks/check_inductor_cuda.py --clouds 1 --dynamic
"""

from __future__ import annotations

import argparse
import sys
import traceback
import types

import torch

# The generated module's first GPU-only step: reaching it means everything before it worked.
_REACHED_RUNTIME = "Could not find an active GPU backend"


def _pretend_h100() -> None:
    """Answer inductor's and Triton's device queries as an sm_90 card would."""
    import torch._inductor.scheduler as scheduler
    from torch._inductor.runtime import hints
    from triton.backends.compiler import GPUTarget
    from triton.runtime.driver import driver

    props = hints.DeviceProperties(type="cuda", index=0, multi_processor_count=132, cc=90, major=9,
                                   regs_per_multiprocessor=65536, max_threads_per_multi_processor=2048,
                                   max_threads_per_block=1024, warp_size=32)
    hints.DeviceProperties.create = classmethod(lambda cls, device: props)
    torch.cuda.get_device_capability = lambda *a, **k: (9, 0)
    torch.cuda.get_device_properties = lambda *a, **k: types.SimpleNamespace(
        name="NVIDIA H100 (stub)", major=9, minor=0, multi_processor_count=132, total_memory=80 << 30,
        regs_per_multiprocessor=65536, max_threads_per_multi_processor=2048, warp_size=32,
        L2_cache_size=50 << 20, gcnArchName="")
    torch.cuda.current_device = lambda: 0
    torch.cuda.device_count = lambda: 1
    scheduler.has_triton = lambda: True

    class StubDriver:
        def get_current_target(self):
            return GPUTarget("cuda", 90, 32)

        def get_current_device(self):
            return 0

        def get_current_stream(self, device=None):
            return 0

        def get_device_interface(self):
            return torch.cuda

        def is_active(self):
            return True

        def get_active_torch_device(self):
            return torch.device("cuda", 0)

    driver.set_active(StubDriver())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clouds", type=int, default=1, help="clouds in the batch (default: 1)")
    ap.add_argument("--points", type=int, default=600, help="points per cloud (default: 600)")
    ap.add_argument("--dynamic", action="store_true",
                    help="symbolic point and sample counts (what a recompile for a new size traces)")
    ap.add_argument("--widths", default="8,8,8,8,8", help="encoder widths (default: 8,8,8,8,8)")
    args = ap.parse_args(argv)
    if torch.version.cuda is None:
        print("check_inductor_cuda: needs a CUDA build of torch (this one is CPU-only)", file=sys.stderr)
        return 2

    import torch._inductor.config as inductor_config
    from torch._dynamo.source import ConstantSource
    from torch._inductor.compile_fx import compile_fx
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.fx.experimental.proxy_tensor import make_fx
    from torch.fx.experimental.symbolic_shapes import DimDynamic, ShapeEnv

    from grt.nn import GaussianRadarTransformer

    inductor_config.joint_graph_constant_folding = False  # it would run ops on the (absent) device
    inductor_config.compile_threads = 1
    _pretend_h100()

    torch.manual_seed(0)
    model = GaussianRadarTransformer(widths=tuple(int(w) for w in args.widths.split(","))).eval()
    sizes = [args.points] * args.clouds
    offset = torch.tensor(sizes).cumsum(0)
    counts = model.sample_counts(offset)
    env = ShapeEnv()
    mode = FakeTensorMode(allow_non_fake_inputs=True, shape_env=env)

    def symbol(name: str, hint: int):
        return env.create_symintnode(env.create_symbol(hint, ConstantSource(name), dynamic_dim=DimDynamic.DYNAMIC),
                                     hint=hint)

    with mode:
        net = model.to("cuda")
        n = symbol("N", sum(sizes)) if args.dynamic else sum(sizes)
        points, features = torch.randn(n, 2, device="cuda"), torch.randn(n, 4, device="cuda")
        dev_offset = offset.to("cuda")
        if args.dynamic:
            counts = [symbol(f"S{level}", c) for level, c in enumerate(counts)]

    def forward(points, features, offset, *num_samples):
        with torch.no_grad():
            return net(points, features, offset, num_samples=list(num_samples)).argmax(1)

    stage = "tracing (make_fx)"
    try:
        with mode:
            graph = make_fx(forward, tracing_mode="real")(points, features, dev_offset, *counts)
            stage = "inductor (lowering, scheduling, kernel sources)"
            compile_fx(graph, [points, features, dev_offset, *counts])
    except Exception as exc:  # noqa: BLE001 - the report is the point
        if _REACHED_RUNTIME in str(exc):
            print(f"ok: {len(graph.graph.nodes)} aten nodes; inductor generated every CUDA kernel "
                  f"(stopped at the GPU runtime, as expected without a GPU); torch {torch.__version__}, "
                  f"{args.clouds} cloud(s), {'symbolic' if args.dynamic else 'static'} sizes")
            return 0
        print(f"FAILED in {stage}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        print("\n".join(traceback.format_exc().splitlines()[-30:]))
        return 1
    print("compile_fx finished without reaching the GPU runtime: unexpected for a machine without a GPU")
    return 1


if __name__ == "__main__":
    sys.exit(main())
