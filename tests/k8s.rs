//! The Kubernetes manifests (`deploy/k8s/`), checked statically: no Kubernetes server can run
//! here. Every resource the kustomization lists parses; every object has the fields its kind
//! requires; selectors select the pods they are meant to and Services point at ports the pods
//! open; every referenced ConfigMap key, Secret and Service exists; and images, ports and
//! config files agree with `deploy/docker-compose.yml` and `deploy/config/`. The grid's Indexed
//! Job (`deploy/k8s/grid/`, a kustomization of its own) is checked the same way, and its
//! completions against `table1 --list` of its own arguments.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use yaml_rust2::{Yaml, YamlLoader};

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn load(path: &Path) -> Vec<Yaml> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    YamlLoader::load_from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn s<'a>(y: &'a Yaml, what: &str) -> &'a str {
    y.as_str()
        .unwrap_or_else(|| panic!("{what} is not a string: {y:?}"))
}

fn list<'a>(y: &'a Yaml, what: &str) -> &'a [Yaml] {
    y.as_vec()
        .map(Vec::as_slice)
        .unwrap_or_else(|| panic!("{what} is not a list: {y:?}"))
}

fn labels(y: &Yaml) -> BTreeMap<String, String> {
    y.as_hash()
        .map(|h| {
            h.iter()
                .map(|(k, v)| {
                    (
                        s(k, "label key").to_string(),
                        s(v, "label value").to_string(),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Every object of the kustomization in `k8s`, with the file it is in.
fn objects(k8s: &Path) -> (Yaml, Vec<(String, Yaml)>) {
    let kustomization = load(&k8s.join("kustomization.yaml")).remove(0);
    assert_eq!(
        s(&kustomization["kind"], "kind"),
        "Kustomization",
        "kustomization.yaml"
    );
    let mut out = Vec::new();
    for r in list(&kustomization["resources"], "resources") {
        let file = s(r, "resource");
        for doc in load(&k8s.join(file)) {
            if !doc.is_null() {
                out.push((file.to_string(), doc));
            }
        }
    }
    (kustomization, out)
}

struct Workload<'a> {
    name: String,
    template_labels: BTreeMap<String, String>,
    pod: &'a Yaml,
}

#[test]
fn the_kubernetes_manifests_are_complete_consistent_and_match_compose() {
    let (kustomization, objects) = objects(&deploy().join("k8s"));
    let mut names = BTreeSet::new();
    let mut workloads = Vec::new();
    let mut services = Vec::new();
    let mut config_maps: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut config_data: BTreeMap<String, String> = BTreeMap::new();
    for (file, o) in &objects {
        let kind = s(&o["kind"], &format!("{file}: kind"));
        let name = s(&o["metadata"]["name"], &format!("{file}: metadata.name"));
        assert!(!s(&o["apiVersion"], "apiVersion").is_empty(), "{file}");
        assert!(
            names.insert((kind.to_string(), name.to_string())),
            "{kind} {name} defined twice"
        );
        match kind {
            "Deployment" | "StatefulSet" => {
                assert_eq!(s(&o["apiVersion"], "apiVersion"), "apps/v1", "{name}");
                let selector = labels(&o["spec"]["selector"]["matchLabels"]);
                let template_labels = labels(&o["spec"]["template"]["metadata"]["labels"]);
                assert!(!selector.is_empty(), "{name}: spec.selector.matchLabels");
                for (k, v) in &selector {
                    assert_eq!(
                        template_labels.get(k),
                        Some(v),
                        "{name}: the selector does not select its own pods"
                    );
                }
                let pod = &o["spec"]["template"]["spec"];
                assert!(
                    !list(&pod["containers"], "containers").is_empty(),
                    "{name}: no containers"
                );
                if kind == "StatefulSet" {
                    assert!(
                        !s(&o["spec"]["serviceName"], "serviceName").is_empty(),
                        "{name}: serviceName"
                    );
                }
                workloads.push((
                    o,
                    Workload {
                        name: name.to_string(),
                        template_labels,
                        pod,
                    },
                ));
            }
            "Service" => services.push(o),
            "ConfigMap" => {
                let data = o["data"].as_hash().expect("ConfigMap data");
                for (k, v) in data {
                    config_data.insert(s(k, "key").to_string(), s(v, "value").to_string());
                }
                config_maps.insert(
                    name.to_string(),
                    data.keys().map(|k| s(k, "key").to_string()).collect(),
                );
            }
            // who may reach whom: tests/k8s_security.rs
            "Namespace" | "NetworkPolicy" => {}
            other => panic!("{file}: a {other} the check does not know"),
        }
    }

    let secrets: BTreeSet<String> = list(&kustomization["secretGenerator"], "secretGenerator")
        .iter()
        .map(|g| s(&g["name"], "secretGenerator name").to_string())
        .collect();
    let images: BTreeSet<String> = ["mscv:latest".to_string()].into();

    // every container: an image of the compose file, referenced config keys and secrets exist
    let mut container_ports: BTreeMap<String, BTreeSet<i64>> = BTreeMap::new();
    for (o, w) in &workloads {
        let mut volumes: BTreeMap<String, &Yaml> = w.pod["volumes"]
            .as_vec()
            .map(|v| {
                v.iter()
                    .map(|x| (s(&x["name"], "volume name").to_string(), x))
                    .collect()
            })
            .unwrap_or_default();
        // a StatefulSet's claims are volumes of its pods too
        for claim in o["spec"]["volumeClaimTemplates"]
            .as_vec()
            .into_iter()
            .flatten()
        {
            volumes.insert(
                s(&claim["metadata"]["name"], "claim name").to_string(),
                claim,
            );
        }
        for v in volumes.values() {
            if let Some(cm) = v["configMap"]["name"].as_str() {
                assert!(config_maps.contains_key(cm), "{}: ConfigMap {cm}", w.name);
            }
            let projected = v["projected"]["sources"].as_vec().into_iter().flatten();
            for secret in v["secret"]["secretName"]
                .as_str()
                .into_iter()
                .chain(projected.filter_map(|p| p["secret"]["name"].as_str()))
            {
                assert!(secrets.contains(secret), "{}: Secret {secret}", w.name);
            }
        }
        for c in list(&w.pod["containers"], "containers") {
            let cname = s(&c["name"], "container name");
            let image = s(&c["image"], "image");
            assert!(images.contains(image), "{}/{cname}: image {image}", w.name);
            for m in c["volumeMounts"].as_vec().into_iter().flatten() {
                let v = s(&m["name"], "mount name");
                assert!(volumes.contains_key(v), "{}/{cname}: no volume {v}", w.name);
            }
            for e in c["env"].as_vec().into_iter().flatten() {
                if let Some(secret) = e["valueFrom"]["secretKeyRef"]["name"].as_str() {
                    assert!(
                        secrets.contains(secret),
                        "{}/{cname}: Secret {secret}",
                        w.name
                    );
                }
            }
            let args: Vec<&str> = c["args"]
                .as_vec()
                .into_iter()
                .flatten()
                .map(|a| s(a, "arg"))
                .collect();
            for a in &args {
                if let Some(file) = a
                    .strip_prefix("--config=/etc/mscv/")
                    .or_else(|| a.strip_prefix("--learner-config=/etc/mscv/"))
                {
                    assert!(
                        config_data.contains_key(file),
                        "{}/{cname}: {file} is not in the ConfigMap",
                        w.name
                    );
                }
            }
            let ports = container_ports.entry(w.name.clone()).or_default();
            for p in c["ports"].as_vec().into_iter().flatten() {
                ports.insert(p["containerPort"].as_i64().expect("containerPort"));
            }
            for probe in ["readinessProbe", "livenessProbe"] {
                if let Some(port) = c[probe]["grpc"]["port"].as_i64() {
                    assert!(
                        ports.contains(&port),
                        "{}/{cname}: {probe} on {port}, which it does not open",
                        w.name
                    );
                }
            }
        }
    }

    // every Service selects a workload's pods and forwards to ports they open
    let mut service_ports: BTreeMap<String, BTreeSet<i64>> = BTreeMap::new();
    for svc in &services {
        let name = s(&svc["metadata"]["name"], "name").to_string();
        let selector = labels(&svc["spec"]["selector"]);
        let selected: Vec<&Workload> = workloads
            .iter()
            .map(|(_, w)| w)
            .filter(|w| {
                selector
                    .iter()
                    .all(|(k, v)| w.template_labels.get(k) == Some(v))
            })
            .collect();
        assert_eq!(
            selected.len(),
            1,
            "Service {name} selects {} workloads",
            selected.len()
        );
        for p in list(&svc["spec"]["ports"], "ports") {
            let port = p["port"].as_i64().expect("port");
            let target = p["targetPort"].as_i64().unwrap_or(port);
            assert!(
                container_ports[&selected[0].name].contains(&target),
                "Service {name}: targetPort {target} is not opened by {}",
                selected[0].name
            );
            service_ports.entry(name.clone()).or_default().insert(port);
        }
    }
    for (o, w) in &workloads {
        if let Some(svc) = o["spec"]["serviceName"].as_str() {
            assert!(
                service_ports.contains_key(svc),
                "{}: serviceName {svc}",
                w.name
            );
        }
    }

    // the same services on the same ports as the compose file, the same config files
    let compose = load(&deploy().join("docker-compose.yml")).remove(0);
    let compose_image = s(&compose["x-service"]["image"], "compose image");
    assert_eq!(compose_image, "${MSCV_IMAGE:-mscv:latest}");
    for (service, port) in [
        ("learner", 50051),
        ("replay", 50052),
        ("model-trainer", 50053),
        ("policy-server", 50061),
    ] {
        let test = list(
            &compose["services"][service]["healthcheck"]["test"],
            "healthcheck",
        );
        let addr = s(test.last().unwrap(), "health address");
        assert_eq!(addr, format!("127.0.0.1:{port}"), "compose {service}");
        let ports = service_ports
            .get(service)
            .unwrap_or_else(|| panic!("no Service {service}"));
        assert!(ports.contains(&port), "Service {service} lacks {port}");
        assert!(
            ports.contains(&9100),
            "Service {service} lacks metrics on 9100"
        );
    }
    for file in [
        "learner.toml",
        "replay.toml",
        "model-trainer.toml",
        "actor.toml",
    ] {
        let compose_text = std::fs::read_to_string(deploy().join("config").join(file)).unwrap();
        assert_eq!(
            config_data.get(file).map(|t| t.trim_end()),
            Some(compose_text.trim_end()),
            "the ConfigMap's {file} differs from deploy/config/{file}"
        );
    }
}

/// The value of `--flag=value` in `args`.
fn flag<'a>(args: &[&'a str], name: &str) -> Option<&'a str> {
    args.iter()
        .find_map(|a| a.strip_prefix(name).and_then(|v| v.strip_prefix('=')))
}

#[test]
fn the_grid_job_is_indexed_over_the_whole_grid_and_shares_one_volume() {
    let grid = deploy().join("k8s/grid");
    let (kustomization, grid_objects) = objects(&grid);
    // a deploy of its own: not among the cluster's resources, in a namespace of its own
    let (cluster, _) = objects(&deploy().join("k8s"));
    for r in list(&cluster["resources"], "resources") {
        assert!(
            !s(r, "resource").contains("grid"),
            "deploy/k8s lists the grid"
        );
    }
    let namespace = s(&kustomization["namespace"], "namespace");
    assert_ne!(namespace, s(&cluster["namespace"], "namespace"));

    let mut jobs = Vec::new();
    let mut claims: BTreeMap<String, &Yaml> = BTreeMap::new();
    let mut names = BTreeSet::new();
    for (file, o) in &grid_objects {
        let kind = s(&o["kind"], &format!("{file}: kind"));
        let name = s(&o["metadata"]["name"], &format!("{file}: metadata.name"));
        assert!(
            names.insert((kind.to_string(), name.to_string())),
            "{kind} {name} defined twice"
        );
        match kind {
            "Job" => {
                assert_eq!(s(&o["apiVersion"], "apiVersion"), "batch/v1", "{name}");
                jobs.push(o);
            }
            "PersistentVolumeClaim" => {
                assert_eq!(s(&o["apiVersion"], "apiVersion"), "v1", "{name}");
                claims.insert(name.to_string(), o);
            }
            "Namespace" => assert_eq!(name, namespace, "{file}"),
            other => panic!("{file}: a {other} the check does not know"),
        }
    }
    assert_eq!(jobs.len(), 1, "one Job");
    let job = jobs[0];
    let name = s(&job["metadata"]["name"], "name");
    let spec = &job["spec"];
    assert_eq!(
        s(&spec["completionMode"], "completionMode"),
        "Indexed",
        "{name}: JOB_COMPLETION_INDEX is set only in an Indexed Job"
    );
    let completions = spec["completions"].as_i64().expect("completions");
    let parallelism = spec["parallelism"].as_i64().expect("parallelism");
    assert!(
        0 < parallelism && parallelism <= completions,
        "{name}: parallelism {parallelism} of {completions}"
    );
    let pod = &spec["template"]["spec"];
    let restart = s(&pod["restartPolicy"], "restartPolicy");
    assert!(
        ["Never", "OnFailure"].contains(&restart),
        "{name}: {restart}"
    );
    if !spec["backoffLimitPerIndex"].is_badvalue() {
        assert!(spec["backoffLimitPerIndex"].as_i64().is_some());
        assert_eq!(
            restart, "Never",
            "backoffLimitPerIndex needs restartPolicy Never"
        );
    }
    // the image's user, and a group that may write the volume
    assert_eq!(pod["securityContext"]["runAsUser"].as_i64(), Some(10001));
    assert_eq!(pod["securityContext"]["fsGroup"].as_i64(), Some(10001));

    let volumes: BTreeMap<String, &Yaml> = list(&pod["volumes"], "volumes")
        .iter()
        .map(|v| (s(&v["name"], "volume name").to_string(), v))
        .collect();
    let containers = list(&pod["containers"], "containers");
    assert_eq!(containers.len(), 1, "{name}: one container, the run");
    let c = &containers[0];
    let image = s(&c["image"], "image");
    let compose = load(&deploy().join("docker-compose.yml")).remove(0);
    assert_eq!(
        format!("${{MSCV_IMAGE:-{image}}}"),
        s(&compose["x-service"]["image"], "compose image"),
        "{name}: image"
    );
    let args: Vec<&str> = list(&c["args"], "args")
        .iter()
        .map(|a| s(a, "arg"))
        .collect();
    assert_eq!(args.first(), Some(&"table1"), "{name}: runs table1");
    assert!(
        flag(&args, "--index").is_none()
            && c["env"].as_vec().into_iter().flatten().all(|e| {
                !["TABLE1_INDEX", "JOB_COMPLETION_INDEX", "TABLE1_SWARM_SLOT"]
                    .contains(&s(&e["name"], "env name"))
            }),
        "{name}: the index must come from JOB_COMPLETION_INDEX"
    );
    let out = flag(&args, "--out").expect("--out");
    // --out on the shared claim, which every pod of the Job mounts
    let mount = list(&c["volumeMounts"], "volumeMounts")
        .iter()
        .find(|m| out.starts_with(s(&m["mountPath"], "mountPath")))
        .unwrap_or_else(|| panic!("{name}: --out={out} is on no mounted volume"));
    let volume = volumes
        .get(s(&mount["name"], "mount name"))
        .expect("the mount's volume");
    let claim_name = s(&volume["persistentVolumeClaim"]["claimName"], "claimName");
    let claim = claims
        .get(claim_name)
        .unwrap_or_else(|| panic!("no PersistentVolumeClaim {claim_name}"));
    let modes: Vec<&str> = list(&claim["spec"]["accessModes"], "accessModes")
        .iter()
        .map(|m| s(m, "access mode"))
        .collect();
    assert_eq!(
        modes,
        ["ReadWriteMany"],
        "{claim_name}: pods on several nodes share it"
    );
    assert!(
        !s(
            &claim["spec"]["resources"]["requests"]["storage"],
            "storage"
        )
        .is_empty()
    );
    if let Some(config) = flag(&args, "--config") {
        assert!(
            config.starts_with(s(&mount["mountPath"], "mountPath")),
            "{name}: --config={config} is on no volume the pod mounts"
        );
    }

    // the report Job (applied once the grid is done): the grid's arguments and --report-only,
    // over the same claim, as the same user
    let report = load(&grid.join("report.yaml")).remove(0);
    assert_eq!(s(&report["apiVersion"], "apiVersion"), "batch/v1");
    assert_eq!(s(&report["kind"], "kind"), "Job");
    assert_eq!(s(&report["metadata"]["namespace"], "namespace"), namespace);
    let report_pod = &report["spec"]["template"]["spec"];
    assert_eq!(s(&report_pod["restartPolicy"], "restartPolicy"), "Never");
    assert_eq!(report_pod["securityContext"], pod["securityContext"]);
    assert_eq!(
        report_pod["volumes"], pod["volumes"],
        "report.yaml: volumes"
    );
    let rc = &list(&report_pod["containers"], "containers")[0];
    assert_eq!(s(&rc["image"], "image"), image, "report.yaml: image");
    assert_eq!(rc["volumeMounts"], c["volumeMounts"], "report.yaml: mounts");
    let report_args: Vec<&str> = list(&rc["args"], "args")
        .iter()
        .map(|a| s(a, "arg"))
        .collect();
    assert_eq!(
        report_args,
        [args.as_slice(), &["--report-only"]].concat(),
        "report.yaml: the grid Job's arguments and --report-only"
    );

    // one completion per run of the grid its arguments describe
    let listed = std::process::Command::new(mscv_tests::binary("table1"))
        .args(&args[1..])
        .arg("--list")
        .env_remove("JOB_COMPLETION_INDEX")
        .output()
        .expect("table1 --list");
    assert!(listed.status.success(), "table1 --list: {listed:?}");
    let runs = String::from_utf8_lossy(&listed.stdout).lines().count();
    assert_eq!(
        completions as usize,
        runs,
        "{name}: completions {completions}, but table1 --list {} has {runs} runs",
        args[1..].join(" ")
    );
}

/// `kubectl` and the venv's `kubernetes-validate` (scripts/setup.sh installs it), or `None` (with
/// a notice) where either is missing; with `MSCV_REQUIRE_DOCKER` set (CI) that is a failure.
fn schema_tools() -> Option<(PathBuf, PathBuf)> {
    let validate = deploy().join("../.deps/venv/bin/kubernetes-validate");
    let kubectl = std::process::Command::new("kubectl")
        .args(["version", "--client"])
        .output()
        .is_ok_and(|o| o.status.success());
    let missing = match (kubectl, validate.is_file()) {
        (true, true) => return Some((PathBuf::from("kubectl"), validate)),
        (false, _) => "kubectl is not installed",
        (true, false) => "kubernetes-validate is missing from .deps/venv (run scripts/setup.sh)",
    };
    assert!(
        std::env::var_os("MSCV_REQUIRE_DOCKER").is_none(),
        "MSCV_REQUIRE_DOCKER is set but the manifests' schema check cannot run: {missing}"
    );
    eprintln!("k8s schemas: skipped: {missing}");
    None
}

/// `kubectl kustomize` of a copy of `dir` (with throwaway credentials from
/// `scripts/make-credentials.sh` where it generates Secrets: the real ones are git-ignored),
/// validated object by object against the official schemas, unknown fields refused; returns how
/// many objects passed.
fn kustomize_and_validate(kubectl: &Path, validate: &Path, dir: &Path, extra: &[&str]) -> usize {
    let work = tempfile::tempdir().unwrap();
    let copy = work.path().join("k8s");
    copy_tree(dir, &copy);
    if !load(&dir.join("kustomization.yaml"))[0]["secretGenerator"].is_badvalue() {
        let made = std::process::Command::new(deploy().join("../scripts/make-credentials.sh"))
            .arg(copy.join("secrets"))
            .output()
            .expect("scripts/make-credentials.sh runs");
        assert!(
            made.status.success(),
            "make-credentials.sh: {}",
            String::from_utf8_lossy(&made.stderr)
        );
    }
    let built = std::process::Command::new(kubectl)
        .arg("kustomize")
        .arg(&copy)
        .output()
        .expect("kubectl runs");
    assert!(
        built.status.success(),
        "kubectl kustomize {}: {}",
        dir.display(),
        String::from_utf8_lossy(&built.stderr)
    );
    let out = work.path().join("built.yaml");
    std::fs::write(&out, &built.stdout).unwrap();
    let mut files = vec![out.clone()];
    files.extend(extra.iter().map(|f| dir.join(f)));
    let mut objects = 0;
    for f in &files {
        objects += load(f).iter().filter(|d| !d.is_null()).count();
    }
    let checked = std::process::Command::new(validate)
        .arg("--strict")
        .args(&files)
        .output()
        .expect("kubernetes-validate runs");
    let report = format!(
        "{}{}",
        String::from_utf8_lossy(&checked.stdout),
        String::from_utf8_lossy(&checked.stderr)
    );
    assert!(
        checked.status.success(),
        "kubernetes-validate --strict refused objects of {}:\n{report}",
        dir.display()
    );
    let passed = report.matches(" passed for resource ").count();
    assert_eq!(
        passed,
        objects,
        "every object of {} validated, none skipped:\n{report}",
        dir.display()
    );
    passed
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_tree(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

#[test]
fn the_kubernetes_manifests_build_with_kustomize_and_pass_the_official_schemas() {
    let Some((kubectl, validate)) = schema_tools() else {
        return;
    };
    // the check itself refuses what it should: an unknown field fails strict validation
    let bad = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(
        bad.path(),
        "apiVersion: v1\nkind: ConfigMap\nmetadata:\n  name: x\nbogus: 1\n",
    )
    .unwrap();
    let refused = std::process::Command::new(&validate)
        .arg("--strict")
        .arg(bad.path())
        .output()
        .expect("kubernetes-validate runs");
    assert!(
        !refused.status.success(),
        "kubernetes-validate --strict passed an object with an unknown field"
    );

    let k8s = deploy().join("k8s");
    let cluster = kustomize_and_validate(&kubectl, &validate, &k8s, &[]);
    // the grid's report Job is applied on its own, after the grid (not in its kustomization)
    let grid = kustomize_and_validate(&kubectl, &validate, &k8s.join("grid"), &["report.yaml"]);
    eprintln!(
        "k8s schemas: {cluster} objects of deploy/k8s and {grid} of deploy/k8s/grid pass \
         kubernetes-validate --strict"
    );
    assert!(
        cluster >= 12,
        "deploy/k8s built {cluster} objects, fewer than it has"
    );
}
