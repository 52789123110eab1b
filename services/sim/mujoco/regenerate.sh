#!/usr/bin/env bash
# Regenerates src/ffi.rs from the installed MuJoCo headers (apt-get install libmujoco-dev libclang-dev).
set -euo pipefail
cd "$(dirname "$0")"
cargo build -p echoloc-mujoco --features regenerate --release
out=$(ls -td ../../../target/release/build/echoloc-mujoco-*/out | head -n1)
cp "$out/bindings.rs" src/ffi.rs
echo "wrote $(pwd)/src/ffi.rs ($(wc -l < src/ffi.rs) lines)"
