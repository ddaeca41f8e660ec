#!/usr/bin/env python3
"""Checks of the deployment files that the generic linters cannot make: the files agree with each
other and with the server (metric names, env variables, ports, drain timeout), and, against a live
server + Prometheus, that the dashboard's queries name exported metrics and evaluate.

Subcommands (tests/deploy/run.sh and integration.sh call them):
  static                         compose, Prometheus, Grafana, Dockerfile, .dockerignore, k8s cross-checks
  local-prom-config OUT TARGET   the shipped Prometheus config, scraping TARGET every 1 s, written to OUT
  dashboard-live METRICS PROMURL dashboard metrics ⊆ the live /metrics text; every query evaluates
Each failure is printed with the file it concerns; the exit status is 1 when any check failed.
"""

import json
import re
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "deploy/compose"
K8S = ROOT / "deploy/k8s"
DASHBOARD = COMPOSE / "grafana/dashboards/lanet.json"
PROM_CONFIG = COMPOSE / "prometheus/prometheus.yml"
HISTOGRAM_SUFFIXES = ("_bucket", "_sum", "_count")
# PromQL words that look like metric names but are functions, keywords or label names.
PROMQL_WORDS = {"sum", "by", "rate", "histogram_quantile", "max", "le", "rpc", "code", "reason",
                "instance", "without", "on", "ignoring", "vector"}

failures = []


def fail(where, message):
    failures.append(f"{where}: {message}")


def rel(path):
    return str(Path(path).resolve().relative_to(ROOT))


def load_yaml(path):
    try:
        docs = list(yaml.safe_load_all(Path(path).read_text()))
    except (OSError, yaml.YAMLError) as e:
        fail(rel(path), f"does not parse as YAML: {e}")
        return []
    return [d for d in docs if d is not None]


def exported_names():
    """Metric names the server registers (src/serve/telemetry.rs, module `names`)."""
    src = (ROOT / "src/serve/telemetry.rs").read_text()
    block = src.split("pub mod names {", 1)[1].split("}", 1)[0]
    names = set(re.findall(r'"(lanet_[a-z0-9_]+)"', block))
    if len(names) < 10:
        fail("src/serve/telemetry.rs", f"found only {len(names)} metric names in `mod names`")
    return names


def server_env_vars():
    """LANET_* variables the binary reads (clap `env = "…"` attributes)."""
    found = set()
    for path in [p for d in ("src/cli", "src/serve", "src/client") for p in (ROOT / d).glob("*.rs")]:
        found |= set(re.findall(r'env = "(LANET_[A-Z0-9_]+)"', path.read_text()))
    return found


def seconds(duration):
    """Seconds of a duration as lanet reads it: a number with its unit (`30s`, `500ms`, `2m`)."""
    match = re.fullmatch(r"\s*([0-9.]+)\s*(ms|s|m|min|h)\s*", str(duration))
    if not match:
        raise ValueError(f"{duration!r} is not a duration like 30s")
    return float(match[1]) * {"ms": 1e-3, "s": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}[match[2]]


def query_metrics(expr):
    """Metric names a PromQL expression selects: its identifiers outside strings, label matchers and
    [ranges], less functions, keywords and grouping labels (an unknown word counts as a metric, so
    a typo fails the check instead of hiding)."""
    stripped = re.sub(r'"[^"]*"', "", expr)
    stripped = re.sub(r"\{[^}]*\}", "", stripped)
    stripped = re.sub(r"\[[^\]]*\]", "", stripped)
    return set(re.findall(r"\b[a-zA-Z_:][a-zA-Z0-9_:]*\b", stripped)) - PROMQL_WORDS


def base_name(metric):
    for suffix in HISTOGRAM_SUFFIXES:
        if metric.endswith(suffix):
            return metric[: -len(suffix)]
    return metric


def dashboard_exprs():
    try:
        dash = json.loads(DASHBOARD.read_text())
    except (OSError, json.JSONDecodeError) as e:
        fail(rel(DASHBOARD), f"does not parse as JSON: {e}")
        return []
    exprs = []
    panels = dash.get("panels") or []
    if not panels:
        fail(rel(DASHBOARD), "has no panels")
    for panel in panels:
        targets = panel.get("targets") or []
        if not targets:
            fail(rel(DASHBOARD), f"panel {panel.get('title')!r} has no queries")
        for t in targets:
            expr = t.get("expr", "")
            if not expr.strip():
                fail(rel(DASHBOARD), f"panel {panel.get('title')!r} has an empty query")
            elif not query_metrics(expr):
                fail(rel(DASHBOARD), f"panel {panel.get('title')!r}: query names no metric: {expr}")
            exprs.append((panel.get("title"), expr))
    return exprs


def check_dashboard_static(names):
    for title, expr in dashboard_exprs():
        for metric in query_metrics(expr):
            if base_name(metric) not in names and metric not in names:
                fail(rel(DASHBOARD), f"panel {title!r} names {metric}, which the server does not "
                                     f"register (src/serve/telemetry.rs)")
    wanted = {"throughput", "latency", "batch", "queue", "caip", "cache", "error"}
    titles = " ".join(str(t).lower() for t, _ in dashboard_exprs())
    for word in sorted(wanted):
        if word not in titles:
            fail(rel(DASHBOARD), f"no panel about {word!r}")


def check_compose():
    path = COMPOSE / "docker-compose.yml"
    docs = load_yaml(path)
    if not docs:
        return
    services = docs[0].get("services") or {}
    for name in ("lanet", "prometheus", "grafana"):
        if name not in services:
            fail(rel(path), f"no service {name!r}")
    for name, service in services.items():
        build = service.get("build")
        if isinstance(build, dict):
            context = (COMPOSE / build.get("context", ".")).resolve()
            if not context.is_dir():
                fail(rel(path), f"{name}: build context {build.get('context')} is not a folder")
            dockerfile = context / build.get("dockerfile", "Dockerfile")
            if not dockerfile.is_file():
                fail(rel(path), f"{name}: {dockerfile} does not exist")
        for volume in service.get("volumes") or []:
            source = volume.split(":", 1)[0] if isinstance(volume, str) else volume.get("source", "")
            if source.startswith((".", "/")) and not (COMPOSE / source).exists():
                fail(rel(path), f"{name}: mounts {source}, which does not exist")
    lanet = services.get("lanet") or {}
    published = {str(p).split(":")[-1] for p in lanet.get("ports") or []}
    for port in ("50051", "9090"):
        if port not in published:
            fail(rel(path), f"lanet does not publish port {port}")
    env = lanet.get("environment") or {}
    for key in env:
        if key.startswith("LANET_") and key not in server_env_vars():
            fail(rel(path), f"lanet sets {key}, which the server does not read")
    for port in lanet.get("ports") or []:
        if not str(port).startswith("127.0.0.1:"):
            fail(rel(path), f"lanet publishes {port} on every host interface (use 127.0.0.1:…)")
    grace = lanet.get("stop_grace_period", "10s")
    drain = seconds(env.get("LANET_DRAIN_TIMEOUT", "30s"))
    if not (str(grace).endswith("s") and float(str(grace)[:-1]) > drain):
        fail(rel(path), f"stop_grace_period {grace} does not exceed the drain timeout {drain} s")

    prom = load_yaml(PROM_CONFIG)
    if prom:
        targets = [t for job in prom[0].get("scrape_configs") or []
                   for sc in job.get("static_configs") or [] for t in sc.get("targets") or []]
        if "lanet:9090" not in targets:
            fail(rel(PROM_CONFIG), f"does not scrape lanet:9090 (targets: {targets})")

    check_compose_secure()

    grafana = COMPOSE / "grafana/provisioning"
    for ds in load_yaml(grafana / "datasources/prometheus.yml")[:1]:
        urls = [d.get("url") for d in ds.get("datasources") or []]
        if "http://prometheus:9090" not in urls:
            fail("grafana datasources", f"no datasource at http://prometheus:9090 ({urls})")
        uids = {d.get("uid") for d in ds.get("datasources") or []}
        dash_uids = {t.get("datasource", {}).get("uid")
                     for p in json.loads(DASHBOARD.read_text()).get("panels", [])
                     for t in p.get("targets", [])}
        if not dash_uids <= uids:
            fail(rel(DASHBOARD), f"queries use datasource uids {dash_uids - uids} not provisioned")
    for prov in load_yaml(grafana / "dashboards/lanet.yml")[:1]:
        paths = [p.get("options", {}).get("path") for p in prov.get("providers") or []]
        mounted = [v.split(":")[1] for v in services.get("grafana", {}).get("volumes") or []
                   if v.startswith("./grafana/dashboards")]
        if not set(paths) & set(mounted):
            fail("grafana dashboard provider", f"reads {paths}, but the dashboards are mounted at {mounted}")


# Variables that name a file the server reads at start (certificates, keys, tokens).
FILE_VARS = ("LANET_TLS_CERT", "LANET_TLS_KEY", "LANET_TLS_CLIENT_CA", "LANET_AUTH_TOKEN_FILE")


def check_compose_secure():
    """The TLS + token override: every file variable names a compose secret of the service."""
    path = COMPOSE / "docker-compose.secure.yml"
    docs = load_yaml(path)
    if not docs:
        fail(rel(path), "is missing or empty")
        return
    lanet = (docs[0].get("services") or {}).get("lanet") or {}
    env = lanet.get("environment") or {}
    defined = set((docs[0].get("secrets") or {}).keys())
    used = {s if isinstance(s, str) else s.get("source") for s in lanet.get("secrets") or []}
    for key, value in env.items():
        if key.startswith("LANET_") and key not in server_env_vars():
            fail(rel(path), f"lanet sets {key}, which the server does not read")
        if key in FILE_VARS:
            name = str(value).removeprefix("/run/secrets/")
            if name not in used or name not in defined:
                fail(rel(path), f"{key}={value} is not a secret of the lanet service")
    for key in ("LANET_TLS_CERT", "LANET_TLS_KEY", "LANET_AUTH_TOKEN_FILE"):
        if key not in env:
            fail(rel(path), f"does not set {key}")


def dockerfile_instructions():
    text = (ROOT / "Dockerfile").read_text()
    joined = re.sub(r"\\\n", " ", text)
    return [line.strip() for line in joined.splitlines() if line.strip() and not line.startswith("#")]


def dockerignore_allows(path):
    """Whether .dockerignore (an allow-list after `*`) lets `path` into the build context."""
    allowed = False
    for line in (ROOT / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = line.lstrip("!").rstrip("/")
        if pattern == "*" or path == pattern or path.startswith(pattern + "/"):
            allowed = negate
    return allowed


def check_dockerfile():
    lines = dockerfile_instructions()
    ci = (ROOT / ".ci/run").read_text()
    builds = [l for l in lines if l.startswith("RUN") and "cargo build" in l]
    if not builds or "cargo build --release --locked" not in builds[0]:
        fail("Dockerfile", "does not build with `cargo build --release --locked`")
    if "cargo build --release --locked" not in ci:
        fail(".ci/run", "no longer runs `cargo build --release --locked`, the Dockerfile's build")
    for line in lines:
        if not line.startswith("COPY") or "--from=" in line:
            continue
        sources = line.split()[1:-1]
        for source in sources:
            if not dockerignore_allows(source):
                fail(".dockerignore", f"keeps {source} (COPY in the Dockerfile) out of the build context")
            if not (ROOT / source).exists():
                if source.endswith("model.safetensors"):
                    # Trained separately; the image cannot be built until it is there.
                    print(f"WARNING: {source} does not exist yet: `docker build` fails until the "
                          f"shipped model is trained", file=sys.stderr)
                else:
                    fail("Dockerfile", f"copies {source}, which does not exist")
    exposed = {p for l in lines if l.startswith("EXPOSE") for p in l.split()[1:]}
    if exposed != {"50051", "50052", "9090"}:
        fail("Dockerfile", f"exposes {sorted(exposed)}, not 50051, 50052 and 9090")
    # The binary listens on loopback by default: the image must say where to listen.
    env = dict(re.findall(r"\b(LANET_[A-Z_]+)=(\S+)", " ".join(l for l in lines if l.startswith("ENV"))))
    for key, port in (("LANET_ADDR", "50051"), ("LANET_METRICS_ADDR", "9090"), ("LANET_PROBE_ADDR", "50052")):
        if env.get(key) != f"0.0.0.0:{port}":
            fail("Dockerfile", f"ENV {key} is {env.get(key)!r}, not 0.0.0.0:{port}")
    health = [l for l in lines if l.startswith("HEALTHCHECK")]
    if health and "127.0.0.1:50052" not in health[0]:
        fail("Dockerfile", "the HEALTHCHECK does not ask the probe listener (127.0.0.1:50052)")
    if not any(l.startswith("USER") and not l.split()[1].startswith(("root", "0")) for l in lines):
        fail("Dockerfile", "runs as root (no non-root USER)")
    if not any(l.startswith("HEALTHCHECK") and "lanet" in l and "health" in l for l in lines):
        fail("Dockerfile", "has no HEALTHCHECK using `lanet health`")
    if not any(l.startswith("ENTRYPOINT") and '"serve"' in l for l in lines):
        fail("Dockerfile", "entry point is not `lanet serve`")


def check_k8s():
    objects = {}
    for path in sorted(K8S.glob("*.yaml")):
        for doc in load_yaml(path):
            objects[doc.get("kind")] = doc
    for kind in ("Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget", "ConfigMap"):
        if kind not in objects:
            fail("deploy/k8s", f"no {kind}")
    if "Deployment" not in objects or "ConfigMap" not in objects:
        return
    config = objects["ConfigMap"]["data"]
    known = server_env_vars()
    for key in config:
        if key.startswith("LANET_") and key not in known:
            fail("deploy/k8s/configmap.yaml", f"sets {key}, which the server does not read")
    pod = objects["Deployment"]["spec"]["template"]
    container = pod["spec"]["containers"][0]
    drain = seconds(config.get("LANET_DRAIN_TIMEOUT", "30s"))
    pre_stop = container.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
    pre_stop_s = float(pre_stop[-1]) if pre_stop and pre_stop[0] == "sleep" else 0.0
    grace = pod["spec"].get("terminationGracePeriodSeconds", 30)
    if grace < pre_stop_s + drain + 5:
        fail("deploy/k8s/deployment.yaml", f"terminationGracePeriodSeconds {grace} < preStop "
                                           f"{pre_stop_s} + drain {drain} + 5 s margin")
    ports = {p["name"]: p["containerPort"] for p in container.get("ports", [])}
    if ports.get("grpc") != 50051 or ports.get("metrics") != 9090 or ports.get("probe") != 50052:
        fail("deploy/k8s/deployment.yaml",
             f"container ports {ports} are not grpc 50051, metrics 9090, probe 50052")
    for key, port in (("LANET_ADDR", 50051), ("LANET_METRICS_ADDR", 9090), ("LANET_PROBE_ADDR", 50052)):
        if config.get(key) != f"0.0.0.0:{port}":
            fail("deploy/k8s/configmap.yaml", f"{key} is {config.get(key)!r}, not 0.0.0.0:{port}")
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        grpc = container.get(probe, {}).get("grpc")
        if not grpc or grpc.get("port") != 50052:
            fail("deploy/k8s/deployment.yaml",
                 f"{probe} is not a native gRPC probe on the probe listener (50052)")
    # Certificates and tokens come from Secrets mounted where the ConfigMap says.
    secret_volumes = {v["name"] for v in pod["spec"].get("volumes", []) if "secret" in v}
    mounts = [(m["mountPath"].rstrip("/") + "/", m["name"]) for m in container.get("volumeMounts", [])]
    for key in FILE_VARS:
        if key not in config:
            continue
        under = [name for mount, name in mounts if config[key].startswith(mount)]
        if not under or under[0] not in secret_volumes:
            fail("deploy/k8s/configmap.yaml", f"{key}={config[key]} is not inside a mounted Secret")
    if "resources" not in container or "limits" not in container["resources"]:
        fail("deploy/k8s/deployment.yaml", "no resource requests/limits")
    labels = pod["metadata"]["labels"]
    for path in sorted(K8S.glob("*.yaml")):
        for doc in load_yaml(path):
            selector = doc.get("spec", {}).get("selector", {})
            selector = selector.get("matchLabels", selector) if doc["kind"] != "Deployment" else {}
            if any(labels.get(k) != v for k, v in selector.items()):
                fail(rel(path), f"selector {selector} does not match the pod labels {labels}")
    annotations = pod["metadata"].get("annotations", {})
    if annotations.get("prometheus.io/port") != "9090":
        fail("deploy/k8s/deployment.yaml", "no prometheus.io scrape annotations on port 9090")
    target = objects["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    if target.get("name") != objects["Deployment"]["metadata"]["name"]:
        fail("deploy/k8s/hpa.yaml", f"scales {target}, not the Deployment")
    headless = [d for p in K8S.glob("*.yaml") for d in load_yaml(p)
                if d["kind"] == "Service" and d["spec"].get("clusterIP") == "None"]
    if not headless:
        fail("deploy/k8s", "no headless Service for client-side balancing")


def cmd_static():
    names = exported_names()
    check_compose()
    check_dashboard_static(names)
    check_dockerfile()
    check_k8s()


def cmd_local_prom_config(out, target):
    """The shipped config with only the target and the interval changed, so the integration check
    runs the file users run."""
    config = load_yaml(PROM_CONFIG)[0]
    config["global"]["scrape_interval"] = "1s"
    config["global"]["evaluation_interval"] = "1s"
    jobs = [j for j in config["scrape_configs"] if j["job_name"] == "lanet"]
    jobs[0]["static_configs"] = [{"targets": [target]}]
    Path(out).write_text(yaml.safe_dump(config, sort_keys=False))


def prom_query(prom_url, expr):
    url = f"{prom_url}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    try:
        with urllib.request.urlopen(url, timeout=10) as response:
            return json.loads(response.read())
    except urllib.error.HTTPError as e:
        return json.loads(e.read() or b"{}")


def cmd_dashboard_live(metrics_file, prom_url):
    live = {line.split("{")[0].split()[0] for line in Path(metrics_file).read_text().splitlines()
            if line and not line.startswith("#")}
    exprs = dashboard_exprs()
    evaluated = 0
    for title, expr in exprs:
        for metric in query_metrics(expr):
            if metric not in live:
                fail(rel(DASHBOARD), f"panel {title!r} names {metric}, absent from the live /metrics")
        # Grafana fills $__rate_interval; 30 s spans many 1 s scrapes.
        answer = prom_query(prom_url, expr.replace("$__rate_interval", "30s"))
        if answer.get("status") != "success":
            fail(rel(DASHBOARD), f"panel {title!r}: Prometheus rejects {expr}: {answer.get('error')}")
            continue
        evaluated += 1
        errors_only = '!="OK"' in expr or "dropped" in expr or "caip" in expr
        if not errors_only and not answer["data"]["result"]:
            fail(rel(DASHBOARD), f"panel {title!r}: {expr} returns no data after the load")
    print(f"dashboard: {len(exprs)} queries, every metric in the live /metrics, {evaluated} evaluated "
          f"by Prometheus")


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    command, args = sys.argv[1], sys.argv[2:]
    commands = {"static": cmd_static, "local-prom-config": cmd_local_prom_config,
                "dashboard-live": cmd_dashboard_live}
    if command not in commands:
        sys.exit(f"unknown subcommand {command!r}\n{__doc__}")
    commands[command](*args)
    for f in failures:
        print(f"FAIL {f}", file=sys.stderr)
    if failures:
        sys.exit(1)
    print(f"{command}: ok")


if __name__ == "__main__":
    main()
