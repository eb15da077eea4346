//! The Kubernetes cluster (`deploy/k8s/`) checked offline for what an admission controller and a
//! reviewer would refuse: every pod meets the Pod Security Standards' `restricted` profile (and
//! a read-only root filesystem, no service account token); every container has resource
//! requests and limits, every server readiness and liveness probes; the NetworkPolicies let
//! only the run's own pods reach replay, the model trainer and the learner; each container
//! mounts exactly the credential files its process reads (the table [`CREDENTIALS`]) and names
//! them with the `MSCV_*_FILE` variables; no token is in an environment value or an argument;
//! and the documented `make-credentials.sh` call makes every generated file and lets every
//! actor id of the manifests insert. The last test runs the same checks on a pod written the
//! way the manifests were before (one token from the environment, no hardening) and expects
//! each of them to refuse it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use yaml_rust2::{Yaml, YamlLoader};

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn load_str(text: &str, what: &str) -> Vec<Yaml> {
    YamlLoader::load_from_str(text).unwrap_or_else(|e| panic!("{what}: {e}"))
}

fn load(path: &Path) -> Vec<Yaml> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    load_str(&text, &path.display().to_string())
}

fn items(y: &Yaml) -> impl Iterator<Item = &Yaml> {
    y.as_vec().into_iter().flatten()
}

fn str_of(y: &Yaml) -> &str {
    y.as_str().unwrap_or("")
}

fn labels(y: &Yaml) -> BTreeMap<String, String> {
    y.as_hash()
        .into_iter()
        .flatten()
        .filter_map(|(k, v)| Some((k.as_str()?.to_string(), v.as_str()?.to_string())))
        .collect()
}

/// The kustomization and every object of its resources.
fn cluster() -> (Yaml, Vec<Yaml>) {
    let k8s = deploy().join("k8s");
    let kustomization = load(&k8s.join("kustomization.yaml")).remove(0);
    let objects = items(&kustomization["resources"])
        .flat_map(|r| load(&k8s.join(str_of(r))))
        .filter(|d| !d.is_null())
        .collect();
    (kustomization, objects)
}

/// A Deployment's or StatefulSet's name, its pods' labels and pod spec.
struct Workload<'a> {
    name: String,
    labels: BTreeMap<String, String>,
    pod: &'a Yaml,
}

fn workloads(objects: &[Yaml]) -> Vec<Workload<'_>> {
    objects
        .iter()
        .filter(|o| ["Deployment", "StatefulSet", "DaemonSet", "Job"].contains(&str_of(&o["kind"])))
        .map(|o| Workload {
            name: str_of(&o["metadata"]["name"]).to_string(),
            labels: labels(&o["spec"]["template"]["metadata"]["labels"]),
            pod: &o["spec"]["template"]["spec"],
        })
        .collect()
}

fn containers(pod: &Yaml) -> impl Iterator<Item = &Yaml> {
    ["initContainers", "containers", "ephemeralContainers"]
        .into_iter()
        .flat_map(move |k| items(&pod[k]))
}

/// What the `restricted` profile (Kubernetes' Pod Security Standards, latest) refuses in `pod`,
/// and what these manifests hold to beyond it: a read-only root filesystem, no service account
/// token, no shared process namespace (which would let one container read another's mounts).
fn restricted_problems(name: &str, pod: &Yaml) -> Vec<String> {
    let mut out = Vec::new();
    let mut no = |what: String| out.push(format!("{name}: {what}"));
    for host in ["hostNetwork", "hostPID", "hostIPC"] {
        if pod[host].as_bool() == Some(true) {
            no(host.to_string());
        }
    }
    if pod["automountServiceAccountToken"].as_bool() != Some(false) {
        no("automountServiceAccountToken is not false (no process calls the API server)".into());
    }
    if pod["shareProcessNamespace"].as_bool() == Some(true) {
        no("shareProcessNamespace".into());
    }
    const VOLUME_TYPES: [&str; 8] = [
        "configMap",
        "csi",
        "downwardAPI",
        "emptyDir",
        "ephemeral",
        "persistentVolumeClaim",
        "projected",
        "secret",
    ];
    for v in items(&pod["volumes"]) {
        for (k, _) in v.as_hash().into_iter().flatten() {
            let k = str_of(k);
            if k != "name" && !VOLUME_TYPES.contains(&k) {
                no(format!("volume {}: {k}", str_of(&v["name"])));
            }
        }
    }
    let psc = &pod["securityContext"];
    if psc["runAsNonRoot"].as_bool() != Some(true) {
        no("securityContext.runAsNonRoot is not true".into());
    }
    if psc["runAsUser"].as_i64().is_none_or(|u| u == 0) {
        no("securityContext.runAsUser is not a non-zero UID".into());
    }
    if !psc["sysctls"].is_badvalue() {
        no("sysctls".into());
    }
    let seccomp_ok = |sc: &Yaml| {
        ["RuntimeDefault", "Localhost"].contains(&str_of(&sc["seccompProfile"]["type"]))
    };
    let pod_seccomp = seccomp_ok(psc);
    for sc in [psc]
        .into_iter()
        .chain(containers(pod).map(|c| &c["securityContext"]))
    {
        if str_of(&sc["appArmorProfile"]["type"]) == "Unconfined" {
            no("appArmorProfile Unconfined".into());
        }
        if !sc["seLinuxOptions"]["type"].is_badvalue()
            || !sc["seLinuxOptions"]["user"].is_badvalue()
            || !sc["seLinuxOptions"]["role"].is_badvalue()
        {
            no("seLinuxOptions".into());
        }
        if sc["windowsOptions"]["hostProcess"].as_bool() == Some(true) {
            no("hostProcess".into());
        }
    }
    for c in containers(pod) {
        let cname = str_of(&c["name"]);
        let sc = &c["securityContext"];
        let mut no = |what: &str| out.push(format!("{name}/{cname}: {what}"));
        if sc["privileged"].as_bool() == Some(true) {
            no("privileged");
        }
        if sc["allowPrivilegeEscalation"].as_bool() != Some(false) {
            no("allowPrivilegeEscalation is not false");
        }
        if !items(&sc["capabilities"]["drop"]).any(|d| str_of(d) == "ALL") {
            no("capabilities.drop lacks ALL");
        }
        if items(&sc["capabilities"]["add"]).any(|a| str_of(a) != "NET_BIND_SERVICE") {
            no("capabilities.add beyond NET_BIND_SERVICE");
        }
        if sc["readOnlyRootFilesystem"].as_bool() != Some(true) {
            no("readOnlyRootFilesystem is not true (writes go to mounted volumes)");
        }
        if sc["runAsNonRoot"].as_bool() == Some(false) || sc["runAsUser"].as_i64() == Some(0) {
            no("runs as root");
        }
        if !pod_seccomp && !seccomp_ok(sc) {
            no("no seccompProfile RuntimeDefault or Localhost");
        }
        if !["", "Default"].contains(&str_of(&sc["procMount"])) {
            no("procMount");
        }
        if items(&c["ports"]).any(|p| !p["hostPort"].is_badvalue()) {
            no("hostPort");
        }
    }
    out
}

/// CPU in cores or memory in bytes, from a Kubernetes quantity.
fn quantity(y: &Yaml) -> Option<f64> {
    if let Some(i) = y.as_i64() {
        return Some(i as f64);
    }
    let s = y.as_str()?;
    for (suffix, scale) in [
        ("Ki", 1024f64),
        ("Mi", 1024f64.powi(2)),
        ("Gi", 1024f64.powi(3)),
        ("Ti", 1024f64.powi(4)),
        ("m", 1e-3),
        ("k", 1e3),
        ("M", 1e6),
        ("G", 1e9),
    ] {
        if let Some(n) = s.strip_suffix(suffix) {
            return n.parse::<f64>().ok().map(|n| n * scale);
        }
    }
    s.parse().ok()
}

/// Resources and probes: requests and limits of CPU and memory on every container; a gRPC
/// server (a port named `grpc`) has a gRPC readiness probe and a gRPC (or, where its health
/// is NOT_SERVING by design for long, TCP) liveness probe on that port; any other long-running
/// container a liveness probe.
fn container_problems(name: &str, pod: &Yaml) -> Vec<String> {
    let mut out = Vec::new();
    for c in items(&pod["containers"]) {
        let cname = str_of(&c["name"]);
        let mut no = |what: String| out.push(format!("{name}/{cname}: {what}"));
        for r in ["cpu", "memory"] {
            let req = quantity(&c["resources"]["requests"][r]);
            let lim = quantity(&c["resources"]["limits"][r]);
            match (req, lim) {
                (Some(req), Some(lim)) if req > 0.0 && req <= lim => {}
                _ => no(format!("{r}: requests {req:?}, limits {lim:?}")),
            }
        }
        let grpc = items(&c["ports"])
            .find(|p| str_of(&p["name"]) == "grpc")
            .and_then(|p| p["containerPort"].as_i64());
        let live = &c["livenessProbe"];
        match grpc {
            Some(port) => {
                if c["readinessProbe"]["grpc"]["port"].as_i64() != Some(port) {
                    no(format!("no gRPC readinessProbe on {port}"));
                }
                if live["grpc"]["port"].as_i64() != Some(port)
                    && live["tcpSocket"]["port"].as_i64() != Some(port)
                {
                    no(format!("no gRPC or TCP livenessProbe on {port}"));
                }
            }
            None => {
                if !["exec", "httpGet", "tcpSocket", "grpc"]
                    .iter()
                    .any(|h| !live[*h].is_badvalue())
                {
                    no("no livenessProbe".into());
                }
            }
        }
    }
    out
}

/// The keys of each Secret the kustomization generates (a `files:` entry's key is its file
/// name, or what precedes `=`).
fn generated_secrets(kustomization: &Yaml) -> BTreeMap<String, BTreeSet<String>> {
    items(&kustomization["secretGenerator"])
        .map(|g| {
            let keys = items(&g["files"])
                .map(|f| {
                    let f = str_of(f);
                    match f.split_once('=') {
                        Some((k, _)) => k.to_string(),
                        None => f.rsplit('/').next().unwrap().to_string(),
                    }
                })
                .collect();
            (str_of(&g["name"]).to_string(), keys)
        })
        .collect()
}

/// The secret keys a container can read, each with the file it is at; a Secret the
/// kustomization does not make, or one reached through the environment, is a problem.
fn mounted_secrets(
    name: &str,
    pod: &Yaml,
    c: &Yaml,
    secrets: &BTreeMap<String, BTreeSet<String>>,
) -> (BTreeMap<String, String>, Vec<String>) {
    let cname = str_of(&c["name"]);
    let mut files = BTreeMap::new();
    let mut problems = Vec::new();
    for e in items(&c["env"]) {
        if !e["valueFrom"]["secretKeyRef"].is_badvalue() {
            problems.push(format!(
                "{name}/{cname}: {} is a Secret's value in the environment",
                str_of(&e["name"])
            ));
        }
    }
    for e in items(&c["envFrom"]) {
        if !e["secretRef"].is_badvalue() {
            problems.push(format!("{name}/{cname}: envFrom a Secret"));
        }
    }
    for m in items(&c["volumeMounts"]) {
        let Some(v) = items(&pod["volumes"]).find(|v| v["name"] == m["name"]) else {
            continue;
        };
        let sources: Vec<(&str, &Yaml)> = match v["secret"]["secretName"].as_str() {
            Some(s) => vec![(s, &v["secret"]["items"])],
            None => items(&v["projected"]["sources"])
                .filter_map(|p| Some((p["secret"]["name"].as_str()?, &p["secret"]["items"])))
                .collect(),
        };
        let base = str_of(&m["mountPath"]).trim_end_matches('/');
        let sub = m["subPath"].as_str();
        for (secret, chosen) in sources {
            let Some(keys) = secrets.get(secret) else {
                problems.push(format!(
                    "{name}/{cname}: Secret {secret} is not one the kustomization makes"
                ));
                continue;
            };
            let paths: Vec<(String, String)> = match chosen.as_vec() {
                Some(list) => list
                    .iter()
                    .map(|i| {
                        (
                            str_of(&i["key"]).to_string(),
                            str_of(&i["path"]).to_string(),
                        )
                    })
                    .collect(),
                None => keys.iter().map(|k| (k.clone(), k.clone())).collect(),
            };
            for (key, path) in paths {
                if !keys.contains(&key) {
                    problems.push(format!("{name}/{cname}: Secret {secret} has no key {key}"));
                }
                match sub {
                    Some(s) if s == path => {
                        files.insert(key, base.to_string());
                    }
                    Some(_) => {}
                    None => {
                        files.insert(key, format!("{base}/{path}"));
                    }
                }
            }
        }
    }
    (files, problems)
}

/// A workload, one of its containers, and each credential file it needs with the variable that
/// names it.
type Needs = (
    &'static str,
    &'static str,
    &'static [(&'static str, &'static str)],
);

/// Which credential files each container may mount, and the variable its process reads each
/// from: what `server_auth` and `Credentials` of each crate read. Replay checks all three
/// roles (`server_auth(None, [Actor, Learner, Trainer])`) and presents none, so it holds
/// digests only; the model trainer presents its own token and checks the learner's RollBack
/// (`server_auth(Some(Trainer), [Trainer, Learner])`); the learner presents its token and
/// its PublishPolicy takes the same (`server_auth(Some(Learner), [Learner])`); an actor
/// presents its actor token; the policy-server reads no credential.
const CREDENTIALS: &[Needs] = &[
    (
        "learner",
        "learner",
        &[("MSCV_TOKEN_FILE", "learner.token")],
    ),
    (
        "replay",
        "replay",
        &[
            ("MSCV_LEARNER_TOKEN_FILE", "learner.sha256"),
            ("MSCV_TRAINER_TOKEN_FILE", "trainer.sha256"),
            ("MSCV_ACTOR_TOKENS_FILE", "actor.tokens"),
        ],
    ),
    ("replay", "actor-0", &[("MSCV_TOKEN_FILE", "actor.token")]),
    ("replay", "actor-1", &[("MSCV_TOKEN_FILE", "actor.token")]),
    (
        "model-trainer",
        "model-trainer",
        &[
            ("MSCV_TOKEN_FILE", "trainer.token"),
            ("MSCV_LEARNER_TOKEN_FILE", "learner.sha256"),
        ],
    ),
    (
        "remote-actor",
        "actor",
        &[("MSCV_TOKEN_FILE", "actor.token")],
    ),
    ("policy-server", "policy-server", &[]),
];

/// Whether an environment value or an argument could be a credential itself: a long run of
/// hex digits (what make-credentials.sh and `openssl rand -hex` make) or a digest.
fn looks_like_token(v: &str) -> bool {
    let v = v.trim();
    v.starts_with("sha256:")
        || v.split(|c: char| !c.is_ascii_hexdigit())
            .any(|run| run.len() >= 32)
}

/// Each container against [`CREDENTIALS`]: it mounts exactly the files listed, each variable
/// names the file it is mounted at, and no token travels in the environment or the arguments.
fn credential_problems(
    workloads: &[Workload<'_>],
    secrets: &BTreeMap<String, BTreeSet<String>>,
) -> Vec<String> {
    let mut out = Vec::new();
    for w in workloads {
        for c in containers(w.pod) {
            let cname = str_of(&c["name"]);
            let (files, mut problems) = mounted_secrets(&w.name, w.pod, c, secrets);
            out.append(&mut problems);
            let Some((_, _, wanted)) = CREDENTIALS
                .iter()
                .find(|(wn, cn, _)| *wn == w.name && *cn == cname)
            else {
                out.push(format!(
                    "{}/{cname}: not in CREDENTIALS: say which credentials it needs",
                    w.name
                ));
                continue;
            };
            let mounted: BTreeSet<&str> = files.keys().map(String::as_str).collect();
            let needed: BTreeSet<&str> = wanted.iter().map(|(_, k)| *k).collect();
            if mounted != needed {
                out.push(format!(
                    "{}/{cname}: mounts {mounted:?}, needs exactly {needed:?}",
                    w.name
                ));
            }
            let env: BTreeMap<&str, &Yaml> = items(&c["env"])
                .map(|e| (str_of(&e["name"]), &e["value"]))
                .collect();
            for (var, key) in *wanted {
                let value = env.get(var).and_then(|v| v.as_str());
                if value.is_none() || value != files.get(*key).map(String::as_str) {
                    out.push(format!(
                        "{}/{cname}: {var} is {value:?}, not the mounted {key} ({:?})",
                        w.name,
                        files.get(*key)
                    ));
                }
            }
            for (var, value) in &env {
                let v = str_of(value);
                if var.contains("TOKEN") && !var.ends_with("_FILE") {
                    out.push(format!(
                        "{}/{cname}: {var}: a token in the environment, not a file",
                        w.name
                    ));
                }
                if looks_like_token(v) {
                    out.push(format!("{}/{cname}: {var} looks like a token", w.name));
                }
            }
            for a in items(&c["args"]).chain(items(&c["command"])) {
                let a = str_of(a);
                if a.starts_with("--token") && !a.starts_with("--token-file") || looks_like_token(a)
                {
                    out.push(format!("{}/{cname}: argument {a:?} holds a token", w.name));
                }
            }
        }
    }
    out
}

fn selects(selector: &Yaml, labels: &BTreeMap<String, String>) -> bool {
    let by_labels = self::labels(&selector["matchLabels"])
        .iter()
        .all(|(k, v)| labels.get(k) == Some(v));
    let by_expressions = items(&selector["matchExpressions"]).all(|e| {
        let value = labels.get(str_of(&e["key"]));
        let values: Vec<&str> = items(&e["values"]).map(str_of).collect();
        match str_of(&e["operator"]) {
            "In" => value.is_some_and(|v| values.contains(&v.as_str())),
            "NotIn" => value.is_none_or(|v| !values.contains(&v.as_str())),
            "Exists" => value.is_some(),
            "DoesNotExist" => value.is_none(),
            _ => false,
        }
    });
    by_labels && by_expressions
}

/// Anyone beyond the namespace's own workloads.
const ANYONE: &str = "(anyone)";

/// For each workload, the ports (0: every port) each source may open connections to: a
/// workload's name, or [`ANYONE`] for a rule with no `from`, a namespace or an address block.
/// A workload no Ingress policy selects takes connections from anyone on every port.
fn ingress(
    objects: &[Yaml],
    workloads: &[Workload<'_>],
) -> BTreeMap<String, BTreeSet<(String, i64)>> {
    let policies: Vec<&Yaml> = objects
        .iter()
        .filter(|o| str_of(&o["kind"]) == "NetworkPolicy")
        .filter(|o| items(&o["spec"]["policyTypes"]).any(|t| str_of(t) == "Ingress"))
        .collect();
    let mut out = BTreeMap::new();
    for w in workloads {
        let mut allowed = BTreeSet::new();
        let selecting: Vec<&&Yaml> = policies
            .iter()
            .filter(|p| selects(&p["spec"]["podSelector"], &w.labels))
            .collect();
        if selecting.is_empty() {
            allowed.insert((ANYONE.to_string(), 0));
        }
        for p in selecting {
            for rule in items(&p["spec"]["ingress"]) {
                let ports: Vec<i64> = match rule["ports"].as_vec() {
                    Some(ports) if !ports.is_empty() => ports
                        .iter()
                        .map(|p| p["port"].as_i64().unwrap_or(0))
                        .collect(),
                    _ => vec![0],
                };
                let mut sources = BTreeSet::new();
                match rule["from"].as_vec() {
                    Some(peers) if !peers.is_empty() => {
                        for peer in peers {
                            if !peer["namespaceSelector"].is_badvalue()
                                || !peer["ipBlock"].is_badvalue()
                                || peer["podSelector"].is_badvalue()
                            {
                                sources.insert(ANYONE.to_string());
                                continue;
                            }
                            for from in workloads {
                                if selects(&peer["podSelector"], &from.labels) {
                                    sources.insert(from.name.clone());
                                }
                            }
                        }
                    }
                    _ => {
                        sources.insert(ANYONE.to_string());
                    }
                }
                for s in &sources {
                    for port in &ports {
                        allowed.insert((s.clone(), *port));
                    }
                }
            }
        }
        out.insert(w.name.clone(), allowed);
    }
    out
}

/// Who must reach whom, and nobody else: the callers of each server in the run, on its gRPC
/// port only (the learner's Act clients are sent to the policy-server; no Prometheus is in
/// the manifests, so no metrics port is open).
const INGRESS: &[(&str, i64, &[&str])] = &[
    (
        "replay",
        50052,
        &["learner", "model-trainer", "remote-actor"],
    ),
    ("model-trainer", 50053, &["learner"]),
    (
        "learner",
        50051,
        &["model-trainer", "policy-server", "remote-actor", "replay"],
    ),
    ("policy-server", 50061, &[ANYONE]),
    ("remote-actor", 0, &[]),
];

fn network_problems(objects: &[Yaml], workloads: &[Workload<'_>]) -> Vec<String> {
    let mut out = Vec::new();
    let default_deny = objects.iter().any(|o| {
        str_of(&o["kind"]) == "NetworkPolicy"
            && o["spec"]["podSelector"]
                .as_hash()
                .is_some_and(|h| h.is_empty())
            && items(&o["spec"]["policyTypes"]).any(|t| str_of(t) == "Ingress")
            && items(&o["spec"]["ingress"]).next().is_none()
    });
    if !default_deny {
        out.push("no NetworkPolicy denies ingress to every pod by default".into());
    }
    let got = ingress(objects, workloads);
    for (name, allowed) in &got {
        let Some((_, port, from)) = INGRESS.iter().find(|(n, _, _)| n == name) else {
            out.push(format!("{name}: not in INGRESS: say who may reach it"));
            continue;
        };
        let want: BTreeSet<(String, i64)> = from.iter().map(|f| (f.to_string(), *port)).collect();
        if allowed != &want {
            out.push(format!(
                "{name}: reachable by {allowed:?}, should be {want:?}"
            ));
        }
    }
    out
}

#[test]
fn the_cluster_pods_are_restricted_bounded_probed_and_fenced_and_hold_only_their_credentials() {
    let (kustomization, objects) = cluster();
    let namespace = objects
        .iter()
        .find(|o| str_of(&o["kind"]) == "Namespace")
        .expect("a Namespace");
    assert_eq!(
        str_of(&kustomization["namespace"]),
        str_of(&namespace["metadata"]["name"])
    );
    let workloads = workloads(&objects);
    assert!(workloads.len() >= 5, "{} workloads", workloads.len());
    let secrets = generated_secrets(&kustomization);
    let mut problems = Vec::new();
    let enforce =
        labels(&namespace["metadata"]["labels"]).remove("pod-security.kubernetes.io/enforce");
    if enforce.as_deref() != Some("restricted") {
        problems.push(format!(
            "the namespace enforces {enforce:?}, not the restricted profile"
        ));
    }
    for w in &workloads {
        problems.extend(restricted_problems(&w.name, w.pod));
        problems.extend(container_problems(&w.name, w.pod));
    }
    problems.extend(credential_problems(&workloads, &secrets));
    problems.extend(network_problems(&objects, &workloads));
    assert!(problems.is_empty(), "deploy/k8s:\n{}", problems.join("\n"));

    // every key the table names is one the kustomization makes
    let made: BTreeSet<&String> = secrets.values().flatten().collect();
    for (w, c, files) in CREDENTIALS {
        for (_, key) in *files {
            assert!(
                made.contains(&key.to_string()),
                "{w}/{c}: {key} is not generated"
            );
        }
    }
}

/// The documented call, `scripts/make-credentials.sh deploy/k8s/secrets ...`, as the
/// kustomization's comment and deploy/README.md give it: its arguments after the folder.
fn documented_call(text: &str, what: &str) -> Vec<String> {
    let line = text
        .lines()
        .find(|l| l.contains("scripts/make-credentials.sh deploy/k8s/secrets"))
        .unwrap_or_else(|| panic!("{what} does not say how to make deploy/k8s/secrets"));
    let after = line.split("deploy/k8s/secrets").nth(1).unwrap();
    // up to a shell comment, or the end of the inline code the call is quoted in
    let mut args = Vec::new();
    for word in after.split_whitespace() {
        if word.starts_with('#') || word.starts_with('`') {
            break;
        }
        let arg = word.trim_end_matches('`');
        if !arg.is_empty() {
            args.push(arg.to_string());
        }
        if arg.len() != word.len() {
            break;
        }
    }
    args
}

#[test]
fn the_documented_credentials_make_every_generated_file_and_cover_every_actor_id() {
    let (kustomization, objects) = cluster();
    let k8s = deploy().join("k8s");
    let from_kustomization = documented_call(
        &std::fs::read_to_string(k8s.join("kustomization.yaml")).unwrap(),
        "kustomization.yaml",
    );
    let from_readme = documented_call(
        &std::fs::read_to_string(deploy().join("README.md")).unwrap(),
        "deploy/README.md",
    );
    assert_eq!(from_kustomization, from_readme, "the two say the same");

    let dir = tempfile::tempdir().unwrap();
    let secrets = dir.path().join("secrets");
    let made = std::process::Command::new(deploy().join("../scripts/make-credentials.sh"))
        .arg(&secrets)
        .args(&from_readme)
        .output()
        .expect("scripts/make-credentials.sh runs");
    assert!(
        made.status.success(),
        "make-credentials.sh {from_readme:?}: {}",
        String::from_utf8_lossy(&made.stderr)
    );
    for g in items(&kustomization["secretGenerator"]) {
        for f in items(&g["files"]) {
            let file = str_of(f).rsplit('=').next().unwrap();
            let rel = file
                .strip_prefix("secrets/")
                .unwrap_or_else(|| panic!("{file}: the generator reads from deploy/k8s/secrets/"));
            assert!(
                secrets.join(rel).is_file(),
                "make-credentials.sh makes no {rel}"
            );
        }
    }
    // the ids actor.tokens grants
    let tokens = std::fs::read_to_string(secrets.join("actor.tokens")).unwrap();
    let ids: Vec<(u64, u64)> = tokens
        .lines()
        .filter(|l| !l.trim_start().starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let ids = l.split_whitespace().next().unwrap();
            if ids == "*" {
                return (0, u64::from(u32::MAX));
            }
            let (lo, hi) = ids.split_once('-').unwrap_or((ids, ids));
            (lo.parse().unwrap(), hi.parse().unwrap())
        })
        .collect();
    let granted = |id: u64| ids.iter().any(|(lo, hi)| (*lo..=*hi).contains(&id));
    // the ids the manifests give: `--actor-id=N`, or `% N + BASE` of a checksum
    let mut checked = 0;
    for w in workloads(&objects) {
        for c in containers(w.pod) {
            let words: Vec<&str> = items(&c["args"])
                .chain(items(&c["command"]))
                .map(str_of)
                .collect();
            for word in &words {
                if let Some(id) = word.strip_prefix("--actor-id=") {
                    let id: u64 = id.parse().unwrap();
                    assert!(granted(id), "{}: actor id {id} is not in {ids:?}", w.name);
                    checked += 1;
                }
                if let Some((_, rest)) = word.split_once("--actor-id $((") {
                    let tail: Vec<&str> = rest.split_whitespace().collect();
                    let at = tail.iter().position(|t| *t == "%").expect("`% N + BASE`");
                    let n: u64 = tail[at + 1].parse().unwrap();
                    assert_eq!(tail[at + 2], "+");
                    let base: u64 = tail[at + 3].trim_end_matches(')').parse().unwrap();
                    for id in [base, base + n - 1] {
                        assert!(granted(id), "{}: actor id {id} is not in {ids:?}", w.name);
                    }
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= 3, "found {checked} actor id settings");
}

/// A replay pod as the manifests had it before they were hardened: one shared token in every
/// container's environment, no security context beyond the UID, no resources, no probe on the
/// actor; and no NetworkPolicy at all.
const BEFORE: &str = r#"
apiVersion: apps/v1
kind: Deployment
metadata:
  name: replay
spec:
  template:
    metadata:
      labels:
        app.kubernetes.io/name: replay
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: replay
          image: mscv:latest
          env:
            - name: MSCV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: mscv-token
                  key: token
          ports:
            - name: grpc
              containerPort: 50052
          readinessProbe:
            grpc:
              port: 50052
        - name: actor-0
          image: mscv:latest
          args: [actor, --actor-id=0]
          env:
            - name: MSCV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: mscv-token
                  key: token
"#;

#[test]
fn the_checks_refuse_the_pods_as_they_were_before_hardening() {
    let objects = load_str(BEFORE, "BEFORE");
    let workloads = workloads(&objects);
    let pod = workloads[0].pod;
    let restricted = restricted_problems("replay", pod).join("\n");
    for want in [
        "runAsNonRoot",
        "seccompProfile",
        "allowPrivilegeEscalation",
        "capabilities.drop lacks ALL",
        "readOnlyRootFilesystem",
        "automountServiceAccountToken",
    ] {
        assert!(
            restricted.contains(want),
            "{want} not refused:\n{restricted}"
        );
    }
    let bounded = container_problems("replay", pod).join("\n");
    for want in [
        "replay/replay: cpu",
        "replay/actor-0: memory",
        "replay/replay: no gRPC or TCP livenessProbe",
        "replay/actor-0: no livenessProbe",
    ] {
        assert!(bounded.contains(want), "{want} not refused:\n{bounded}");
    }
    let secrets: BTreeMap<String, BTreeSet<String>> =
        [("mscv-token".to_string(), ["token".to_string()].into())].into();
    let credentials = credential_problems(&workloads, &secrets).join("\n");
    for want in [
        "replay/replay: MSCV_TOKEN is a Secret's value in the environment",
        "replay/replay: MSCV_TOKEN: a token in the environment",
        "replay/replay: MSCV_LEARNER_TOKEN_FILE is None",
        "replay/actor-0: MSCV_TOKEN_FILE is None",
    ] {
        assert!(
            credentials.contains(want),
            "{want} not refused:\n{credentials}"
        );
    }
    let network = network_problems(&objects, &workloads).join("\n");
    assert!(
        network.contains("no NetworkPolicy denies ingress"),
        "{network}"
    );
    assert!(
        network.contains("replay: reachable by {(\"(anyone)\", 0)}"),
        "{network}"
    );
    // and a token or digest in plain sight is seen
    assert!(looks_like_token(&"ab12".repeat(16)));
    assert!(looks_like_token("sha256:00"));
    assert!(!looks_like_token("/run/secrets/mscv/actor.token"));
}
