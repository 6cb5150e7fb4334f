#!/bin/bash
# start-up, each command 3 times (wall and CPU by /usr/bin/time), the load before and after
cd "$(dirname "$0")/../../.."
uptime
for i in 1 2 3; do
  /usr/bin/time -f "torch-import wall %e cpu %U+%S" .venv/bin/python -c "import torch" 
  /usr/bin/time -f "numpy-import wall %e cpu %U+%S" .venv/bin/python -c "import numpy" 
  /usr/bin/time -f "version wall %e cpu %U+%S" .venv/bin/dcmik --version > /dev/null
  /usr/bin/time -f "help wall %e cpu %U+%S" .venv/bin/dcmik --help > /dev/null
  /usr/bin/time -f "solve1 wall %e cpu %U+%S" .venv/bin/dcmik solve --urdf franka_panda/panda.urdf --ee-link panda_hand --method exact --pose 0.5,0.1,0.4 --out /tmp/latency_s1.json > /dev/null
done
uptime
