#!/usr/bin/env bash
# Deployment checks (called by .ci/run; also runnable alone after `cargo build --release --locked`):
#   hadolint on the Dockerfile; kubernetes-validate --strict on every manifest in deploy/k8s/;
#   cross-checks of compose / Grafana / Dockerfile / k8s against the server (deploy_checks.py static);
#   promtool check config on the shipped Prometheus config; the live integration check.
# Tools: a venv under target/ (LANET_DEPLOY_VENV), and Debian's prometheus package when promtool is missing.
set -euo pipefail
cd "$(dirname "$0")/../.."

venv="${LANET_DEPLOY_VENV:-target/deploy-venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
timeout 300 "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/deploy/requirements.txt
if ! command -v promtool > /dev/null || ! command -v prometheus > /dev/null; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  timeout 300 $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive timeout 300 $sudo apt-get install -y -qq prometheus > /dev/null
fi

echo "-- hadolint Dockerfile"
"$venv/bin/hadolint" Dockerfile
echo "-- kubernetes-validate --strict deploy/k8s/*.yaml"
"$venv/bin/kubernetes-validate" --strict --quiet deploy/k8s/*.yaml
echo "-- deploy_checks.py static"
"$venv/bin/python" tests/deploy/deploy_checks.py static
echo "-- promtool check config deploy/compose/prometheus/prometheus.yml"
promtool check config deploy/compose/prometheus/prometheus.yml
echo "-- integration: lanet serve + Prometheus"
timeout 240 tests/deploy/integration.sh "$venv/bin/python"
