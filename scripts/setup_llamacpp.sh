#!/usr/bin/env bash
# Creates .venv-llamacpp with llama-cpp-python built from its source package for the CPU only, used only
# by bench/qa_latency.py to time llama.cpp on SmolLM2's own GGUF beside the project's decode paths (the
# `llamacpp` extra in pyproject.toml names the same package). It is never part of the default install or
# the test suite: the build compiles llama.cpp, about 17 minutes on 2 cores, so it runs at the lowest CPU
# priority and leaves the machine usable. Needs a C/C++ compiler and CMake (pip fetches CMake if absent).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/side_venv.sh
side_venv .venv-llamacpp llama_cpp
# CPU only: every GPU backend off, no BLAS (llama.cpp's own CPU kernels, as users run it), tuned to this
# CPU's instruction set; no tests, examples or servers to build.
export CMAKE_ARGS="-DGGML_CUDA=OFF -DGGML_METAL=OFF -DGGML_VULKAN=OFF -DGGML_HIP=OFF -DGGML_SYCL=OFF \
-DGGML_BLAS=OFF -DGGML_NATIVE=ON -DLLAMA_BUILD_TESTS=OFF -DLLAMA_BUILD_EXAMPLES=OFF -DLLAMA_BUILD_SERVER=OFF"
export CMAKE_BUILD_PARALLEL_LEVEL=${CMAKE_BUILD_PARALLEL_LEVEL:-$(nproc)}
quiet nice -n 19 .venv-llamacpp/bin/pip install --no-binary llama-cpp-python \
  "llama-cpp-python>=0.3,<0.4"
.venv-llamacpp/bin/python -c "import llama_cpp; print('llama-cpp-python', llama_cpp.__version__)"
