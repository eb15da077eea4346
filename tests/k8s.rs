//! The Kubernetes manifests (`deploy/k8s/`), checked statically: no Kubernetes server can run
//! here. Every resource the kustomization lists parses; every object has the fields its kind
//! requires; selectors select the pods they are meant to and Services point at ports the pods
//! open; every referenced ConfigMap key, Secret and Service exists; and images, ports and
//! config files agree with `deploy/docker-compose.yml` and `deploy/config/`.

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

/// Every object of the kustomization, with the file it is in.
fn objects() -> (Yaml, Vec<(String, Yaml)>) {
    let k8s = deploy().join("k8s");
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
    let (kustomization, objects) = objects();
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
            "Namespace" => {}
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
