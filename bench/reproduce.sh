#!/usr/bin/env bash
# The published results through the one evaluation driver and its presets (docs/RESULTS.md):
# London paper methods and the ten side by side, Wall Street's six CNNs (robust), London's
# compass rows (robust, one seed), Vancouver's city-scale table (cityscale preset), StreetLearn
# leave one area out (loao preset). Each run prints its table and writes artifacts/eval/<run>/
# in the warehouse.
# Usage: bash bench/reproduce.sh WAREHOUSE [london|wallstreet|compass|vancouver|loao ...]
set -euo pipefail
cd "$(dirname "$0")/.."
WH=${1:?usage: bash bench/reproduce.sh WAREHOUSE [parts...]}
shift
parts=${*:-london wallstreet compass vancouver}
B=${BSDPIPE:-bsdpipe}
SL=${BSDPIPE_STREETLEARN:-../shared/data/streetlearn}
OSM=${BSDPIPE_DATA:-../shared/data/osm}
for part in $parts; do
  case $part in
    london)
      $B build --city london --warehouse "$WH" -q
      $B evaluate --preset paper --city london --warehouse "$WH" --run paper-s0 --no-figures
      $B evaluate --preset paper --city london --warehouse "$WH" --seed 1 --no-figures \
        --methods turns,bsd,bsd+turns,ll+signed,ll+turns,hmm,hmm+heading,hmm+viterbi,hmm+odometry,hmm+edge \
        --run ten-s1 ;;
    wallstreet)
      $B graph --city wallstreet --nodes "$SL/wallstreet5k/nodes.parquet" \
        --edges "$SL/wallstreet5k/edges.parquet" --turn-threshold 30 --turn-rule gt \
        --warehouse "$WH" -q
      $B routes build --city wallstreet --warehouse "$WH" -q
      for n in alexnet resnet18 resnet50 vgg densenet161 googlenet; do
        $B estimates import --city wallstreet "$SL/wallstreet5k/estimates/$n.parquet" \
          --name "$n" --warehouse "$WH" -q
      done
      $B evaluate --preset robust --city wallstreet --warehouse "$WH" \
        --estimates alexnet,resnet18,resnet50,vgg,densenet161,googlenet \
        --test-routes "$SL/wallstreet5k/test_routes.parquet" --methods hmm+heading \
        --set routes.tuning_count=1000 ;;
    loao)
      # leave one area out: each StreetLearn area reported with everything fitted on the other
      for c in wallstreet unionsquare; do
        $B graph --city $c --nodes "$SL/${c}5k/nodes.parquet" --edges "$SL/${c}5k/edges.parquet" \
          --turn-threshold 30 --turn-rule gt --warehouse "$WH" -q
        $B routes build --city $c --warehouse "$WH" -q
        for n in alexnet resnet18 resnet50 vgg densenet161 googlenet; do
          $B estimates import --city $c "$SL/${c}5k/estimates/$n.parquet" --name "$n" \
            --warehouse "$WH" -q
        done
      done
      $B evaluate --preset loao --city unionsquare --warehouse "$WH" \
        --test-routes "$SL/unionsquare5k/test_routes.parquet" --set routes.tune_city=wallstreet
      $B evaluate --preset loao --city wallstreet --warehouse "$WH" \
        --test-routes "$SL/wallstreet5k/test_routes.parquet" --set routes.tune_city=unionsquare ;;
    compass)
      $B build --city london --warehouse "$WH" -q
      $B evaluate --preset robust --city london --warehouse "$WH" --seed 0 \
        --set threshold.max_false_pct=0.5 --set routes.tuning_count=1000 \
        --methods hmm+odometry,hmm+odometry+compass --set assumptions.models=assumed \
        --set "assumptions.odometry_sigmas=[0.85, 1, 1.2]" --run compass-s0 ;;
    vancouver)
      $B build --city vancouver --osm "$OSM/vancouver-2015.osm.pbf" --warehouse "$WH" -q
      $B evaluate --preset cityscale --city vancouver --warehouse "$WH" --run cityscale-v5 ;;
    *) echo "reproduce: unknown part $part (london, wallstreet, compass, vancouver, loao)" >&2
       exit 2 ;;
  esac
done
