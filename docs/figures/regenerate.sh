#!/usr/bin/env bash
# Regenerates every figure of docs/reproduction.md from the shipped
# scenario fixtures. Run from the repository root:
#   bash docs/figures/regenerate.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release -q -p sbw-cli
for f in tests/scenarios/*.toml; do
  name=$(basename "$f" .toml)
  ./target/release/sbw sim "$f" --plot "docs/figures/$name.png" > "docs/figures/$name.txt"
done
echo "figures and summaries written to docs/figures/"
