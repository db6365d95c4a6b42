#!/usr/bin/env bash
# Rebuild every table and figure of docs/results.md from the published reference grid.
#   docs/results/rebuild.sh [DB]     (default: results/quick.sqlite; run from the repository root)
# Works on a partial grid (each report says what is missing); the page's prose is written by
# hand from these outputs, and names the commit and the grid's state it was written at.
set -euo pipefail
DB=${1:-results/quick.sqlite}
OUT=docs/results
report() { lrlbench report --db "$DB" --experiment quick "$@"; }

report --table --order forward --format md --out "$OUT/table1.md"
report --table --order reverse --format md --out "$OUT/table1-reverse.md"
report --table --order shuffled --format md --out "$OUT/table1-shuffled.md"
report --table --order forward --against paper --format md --out "$OUT/against-paper.md"
report --claims --format md --out "$OUT/claims.md"
report --forgetting --order forward --format md --out "$OUT/forgetting.md"
report --comparisons --order forward --format md --out "$OUT/comparisons.md"
report --fig 2 --order forward --out "$OUT/fig2.png"
report --fig 3 --order forward --out "$OUT/fig3.png"
report --fig 4 --out "$OUT/fig4.png"
report --fig matrix --order forward --out "$OUT/figmatrix.png"
report --fig drift --order forward --out "$OUT/figdrift.png"
report --fig profiles --order forward --out "$OUT/figprofiles.png"
