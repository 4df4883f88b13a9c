//! The cluster launch files, checked as far as a machine without Slurm or Kubernetes allows:
//! every script passes `bash -n`; every Kubernetes manifest parses as YAML and names what it uses
//! consistently (the entry-point scripts in the image exist in this checkout, the environment
//! variables it sets are ones the scripts read, its ConfigMaps, Secrets and volume claims are defined
//! here or made by `make-certs.sh`, the Service selects the learner's pods and port); the omt config in
//! the ConfigMap and `config/cluster.toml` load; the Slurm script is a heterogeneous job that requeues;
//! `make-certs.sh` makes certificates that openssl verifies against the CA, with the key usages TLS
//! needs.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use omt_tests::process::output_within;
use serde::Deserialize;
use serde_yaml::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn cluster() -> PathBuf {
    repo().join("deploy/cluster")
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn files(dir: &Path, ext: &[&str]) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| ext.iter().any(|x| e == *x)))
        .collect();
    out.sort();
    out
}

/// The documents of a YAML stream (`what` names it in a failure).
fn yaml_docs(text: &str, what: &str) -> Vec<Value> {
    serde_yaml::Deserializer::from_str(text)
        .map(|doc| Value::deserialize(doc).unwrap_or_else(|e| panic!("{what}: not YAML: {e}")))
        .filter(|value| !value.is_null())
        .collect()
}

/// Every manifest document of deploy/cluster/k8s, with the file it came from.
fn manifests() -> Vec<(PathBuf, Value)> {
    let mut docs = Vec::new();
    for path in files(&cluster().join("k8s"), &["yaml", "yml"]) {
        let what = path.display().to_string();
        docs.extend(yaml_docs(&read(&path), &what).into_iter().map(|d| (path.clone(), d)));
    }
    docs
}

fn actor_jobs(args: &[&str]) -> std::process::Output {
    output_within(
        Command::new("bash").arg(cluster().join("k8s/actor-jobs.sh")).args(args),
        120,
        "actor-jobs.sh",
    )
}

/// The manifests `actor-jobs.sh --certs DIR` prints (`--secrets`: the Secrets instead of the Jobs).
fn generated(certs: &Path, secrets: bool) -> Vec<Value> {
    let mut args = vec!["--certs", certs.to_str().unwrap()];
    if secrets {
        args.push("--secrets");
    }
    let out = actor_jobs(&args);
    assert!(out.status.success(), "actor-jobs.sh {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    yaml_docs(&String::from_utf8_lossy(&out.stdout), &format!("actor-jobs.sh {args:?}"))
}

/// A make-certs.sh folder as docs/cluster.md makes it for Kubernetes: `actors` actors, their files
/// named where each pod mounts its Secret.
fn k8s_certs(actors: &str) -> tempfile::TempDir {
    let certs = tempfile::tempdir().unwrap();
    let out = make_certs(&[
        "--out",
        certs.path().to_str().unwrap(),
        "--cert-path",
        "/etc/omt/certs",
        "--learner-host",
        "omt-learner",
        "--actors",
        actors,
        "--run",
        "k8s-run",
    ]);
    assert!(out.status.success(), "make-certs.sh: {}", String::from_utf8_lossy(&out.stderr));
    certs
}

/// The keys a Secret holds, whether written as text (`stringData`) or base64 (`data`).
fn secret_keys(secret: &Value) -> BTreeSet<String> {
    ["stringData", "data"]
        .iter()
        .filter_map(|field| secret[*field].as_mapping())
        .flat_map(|m| m.keys().map(|k| s(k).to_owned()))
        .collect()
}

fn s(v: &Value) -> &str {
    v.as_str().unwrap_or_default()
}

/// The `OMT_*` names a text mentions.
fn omt_vars(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let bytes = text.as_bytes();
    let mut i = 0;
    while let Some(at) = text[i..].find("OMT_") {
        let start = i + at;
        let mut end = start + 4;
        while end < bytes.len() && (bytes[end].is_ascii_uppercase() || bytes[end] == b'_') {
            end += 1;
        }
        out.insert(text[start..end].to_owned());
        i = end;
    }
    out
}

#[test]
fn every_script_passes_bash_n() {
    let mut scripts = files(&cluster(), &["sh", "sbatch"]);
    scripts.extend(files(&cluster().join("k8s"), &["sh"]));
    scripts.extend(files(&repo().join("deploy"), &["sh"]));
    assert!(scripts.len() >= 6, "{scripts:?}");
    for script in scripts {
        let out = output_within(Command::new("bash").arg("-n").arg(&script), 60, "bash -n");
        assert!(
            out.status.success(),
            "bash -n {}: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn the_kubernetes_manifests_parse_and_refer_to_what_exists() {
    // What make-certs.sh writes, for the keys of the Secrets and of the generated ConfigMap omt-zenoh,
    // and the actors' Jobs and Secrets that actor-jobs.sh prints for it.
    let certs = k8s_certs("3");
    let mut docs = manifests();
    for secrets in [false, true] {
        let from = PathBuf::from(format!("actor-jobs.sh --certs{}", if secrets { " --secrets" } else { "" }));
        docs.extend(generated(certs.path(), secrets).into_iter().map(|d| (from.clone(), d)));
    }
    let kinds: Vec<(String, String)> =
        docs.iter().map(|(_, d)| (s(&d["kind"]).to_owned(), s(&d["metadata"]["name"]).to_owned())).collect();
    for (path, d) in &docs {
        assert!(
            !s(&d["apiVersion"]).is_empty() && !s(&d["kind"]).is_empty(),
            "{}: apiVersion and kind",
            path.display()
        );
        assert!(!s(&d["metadata"]["name"]).is_empty(), "{}: metadata.name", path.display());
    }
    let has = |kind: &str, name: &str| kinds.iter().any(|(k, n)| k == kind && n == name);
    for want in [
        ("Deployment", "omt-learner"),
        ("Service", "omt-learner"),
        ("Job", "omt-actor-0"),
        ("Job", "omt-actor-2"),
        ("ConfigMap", "omt-config"),
    ] {
        assert!(has(want.0, want.1), "no {} {} among {kinds:?}", want.0, want.1);
    }
    let doc = |kind: &str, name: &str| {
        &docs.iter().find(|(_, d)| s(&d["kind"]) == kind && s(&d["metadata"]["name"]) == name).unwrap().1
    };

    // A Secret or ConfigMap key is a file of one holder's folder (never of the CA's, `ca/`).
    let made = |key: &str| {
        std::fs::read_dir(certs.path())
            .unwrap()
            .flatten()
            .any(|d| d.file_name() != "ca" && d.path().join(key).exists())
    };

    let scripts = read(&cluster().join("learner.sh")) + &read(&cluster().join("actor.sh"));
    let read_vars = omt_vars(&scripts);
    let config_map = doc("ConfigMap", "omt-config");
    let config_keys: Vec<&str> = config_map["data"].as_mapping().unwrap().keys().map(s).collect();
    let run_toml = s(&config_map["data"]["run.toml"]);
    omt_common::config::Config::from_toml(run_toml, Path::new("k8s/configmap.yaml run.toml"))
        .unwrap_or_else(|e| panic!("{e}"));

    let pods: Vec<(&str, &str)> = kinds
        .iter()
        .filter(|(k, _)| k == "Job" || k == "Deployment")
        .map(|(k, n)| (k.as_str(), n.as_str()))
        .collect();
    assert_eq!(pods.len(), 4, "the learner and 3 actors: {pods:?}");
    for (kind, name) in pods {
        let pod = &doc(kind, name)["spec"]["template"]["spec"];
        let volumes = pod["volumes"].as_sequence().unwrap();
        for c in pod["containers"].as_sequence().unwrap() {
            let command = s(&c["command"][0]);
            let local = repo().join(
                command
                    .strip_prefix("/opt/omt/")
                    .unwrap_or_else(|| panic!("{name}: {command} is not under /opt/omt")),
            );
            assert!(local.exists(), "{name}: {command} is not in this checkout ({})", local.display());
            for env in c["env"].as_sequence().unwrap() {
                let var = s(&env["name"]);
                assert!(
                    read_vars.contains(var),
                    "{name}: sets {var}, which learner.sh and actor.sh never read"
                );
                if let Some(key) = s(&env["value"]).strip_prefix("/etc/omt/config/") {
                    assert!(config_keys.contains(&key), "{name}: {var} names {key}, not a key of omt-config");
                }
            }
            for m in c["volumeMounts"].as_sequence().unwrap() {
                assert!(
                    volumes.iter().any(|v| v["name"] == m["name"]),
                    "{name}: mounts undefined volume {:?}",
                    m["name"]
                );
            }
        }
        for v in volumes {
            if let Some(cm) = v.get("configMap") {
                let cm_name = s(&cm["name"]);
                if cm_name == "omt-zenoh" {
                    // Made from make-certs.sh's JSON5 files (docs/cluster.md).
                    for item in cm.get("items").and_then(|i| i.as_sequence()).into_iter().flatten() {
                        assert!(
                            made(s(&item["key"])),
                            "{name}: omt-zenoh key {:?} is not a file make-certs.sh writes",
                            item["key"]
                        );
                    }
                } else {
                    assert!(has("ConfigMap", cm_name), "{name}: ConfigMap {cm_name} is not defined");
                }
            }
            if let Some(secret) = v.get("secret") {
                let secret_name = s(&secret["secretName"]);
                assert!(has("Secret", secret_name), "{name}: Secret {secret_name} is not defined");
                // secrets.yaml's shape of a Secret and actor-jobs.sh's Secret of that name agree.
                let shapes: BTreeSet<BTreeSet<String>> = docs
                    .iter()
                    .filter(|(_, d)| s(&d["kind"]) == "Secret" && s(&d["metadata"]["name"]) == secret_name)
                    .map(|(_, d)| secret_keys(d))
                    .collect();
                assert_eq!(shapes.len(), 1, "Secret {secret_name} is documented with other keys: {shapes:?}");
                for key in shapes.iter().flatten() {
                    assert!(
                        made(key.as_str()),
                        "Secret {secret_name}: {key:?} is not a file make-certs.sh writes"
                    );
                }
            }
            if let Some(pvc) = v.get("persistentVolumeClaim") {
                assert!(
                    has("PersistentVolumeClaim", s(&pvc["claimName"])),
                    "{name}: claim {:?} undefined",
                    pvc["claimName"]
                );
            }
        }
    }
    // The learner's Service selects its pods and port.
    let service = doc("Service", "omt-learner");
    let learner = doc("Deployment", "omt-learner");
    let labels = learner["spec"]["template"]["metadata"]["labels"].as_mapping().unwrap();
    for (k, v) in service["spec"]["selector"].as_mapping().unwrap() {
        assert_eq!(labels.get(k), Some(v), "the Service's selector {k:?} does not match the learner's pods");
    }
    assert_eq!(service["spec"]["ports"][0]["port"].as_u64(), Some(7447));
    let target = s(&service["spec"]["ports"][0]["targetPort"]);
    assert!(learner["spec"]["template"]["spec"]["containers"][0]["ports"]
        .as_sequence()
        .unwrap()
        .iter()
        .any(|p| s(&p["name"]) == target));
    assert_eq!(learner["spec"]["replicas"].as_u64(), Some(1));
}

/// The text openssl prints of `args` (run on a file).
fn openssl(args: &[&str]) -> String {
    let out = output_within(Command::new("openssl").args(args), 60, "openssl");
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A generated Secret's files as its pod sees them: each `data` value decoded into `dir`.
fn mount_secret(secret: &Value, dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    for (key, value) in secret["data"].as_mapping().unwrap() {
        let encoded = dir.join(".encoded");
        std::fs::write(&encoded, s(value)).unwrap();
        let out = output_within(Command::new("base64").arg("-d").arg(&encoded), 60, "base64 -d");
        assert!(out.status.success(), "{key:?}: not base64");
        std::fs::write(dir.join(s(key)), out.stdout).unwrap();
        std::fs::remove_file(encoded).unwrap();
    }
}

/// Each actor's Job mounts one Secret, its own, which holds exactly its folder of make-certs.sh: its
/// certificate (whose common name is the Job's actor id) and key, the CA certificate and its Zenoh
/// config, and nothing of the CA's key or another actor's. actor.sh, run with the Job's environment
/// and that Secret's files, starts that one actor with that config.
#[test]
fn each_actor_pod_mounts_only_its_own_folder() {
    let certs = k8s_certs("3");
    let jobs = generated(certs.path(), false);
    let secrets = generated(certs.path(), true);
    assert_eq!((jobs.len(), secrets.len()), (3, 3));
    // The Jobs of --actors 3 are those of the folders of make-certs.sh --actors 3.
    let out = actor_jobs(&["--actors", "3"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(yaml_docs(&String::from_utf8_lossy(&out.stdout), "actor-jobs.sh --actors 3"), jobs);

    let holder = |dir: &str, file: &str| read(&certs.path().join(dir).join(file));
    let ca_key = holder("ca", "ca.key");
    let keys: Vec<(String, String)> =
        (0..3).map(|i| (i.to_string(), holder(&format!("actor-{i}"), &format!("actor-{i}.key")))).collect();
    let pods = tempfile::tempdir().unwrap();
    let bin = stub_actor(pods.path(), "exit 0");
    let config = pods.path().join("run.toml");
    std::fs::write(&config, "").unwrap();
    let mut ids = BTreeSet::new();
    for job in &jobs {
        let pod = &job["spec"]["template"]["spec"];
        let container = &pod["containers"][0];
        let env: Vec<(&str, &str)> =
            container["env"].as_sequence().unwrap().iter().map(|e| (s(&e["name"]), s(&e["value"]))).collect();
        let var = |name: &str| env.iter().find(|(n, _)| *n == name).map(|(_, v)| *v);
        let id = var("OMT_INDEX").unwrap();
        assert!(ids.insert(id.to_owned()), "actor {id} has two Jobs");
        assert_eq!(s(&job["metadata"]["name"]), format!("omt-actor-{id}"));
        assert_eq!((var("OMT_ACTORS"), var("OMT_FIRST_ID"), var("OMT_HOST_ROUTER")), (Some("1"), None, None));
        // The restart semantics: the container is restarted in place, within a budget per actor.
        assert_eq!(s(&pod["restartPolicy"]), "OnFailure");
        assert_eq!(job["spec"]["backoffLimit"].as_u64(), Some(100));

        // One Secret, its own, mounted where actor.sh looks for its certificates; the other volumes
        // are the shared config and rooms, which hold no key.
        let volumes = pod["volumes"].as_sequence().unwrap();
        let secret_volumes: Vec<&Value> = volumes.iter().filter(|v| v.get("secret").is_some()).collect();
        assert_eq!(secret_volumes.len(), 1, "actor {id}: {secret_volumes:?}");
        let secret_name = format!("omt-actor-{id}-tls");
        assert_eq!(s(&secret_volumes[0]["secret"]["secretName"]), secret_name);
        for v in volumes.iter().filter(|v| v.get("secret").is_none()) {
            let shared = s(&v["configMap"]["name"]) == "omt-config"
                || s(&v["persistentVolumeClaim"]["claimName"]) == "omt-rooms";
            assert!(shared, "actor {id} mounts {v:?}");
        }
        let mount = container["volumeMounts"]
            .as_sequence()
            .unwrap()
            .iter()
            .find(|m| m["name"] == secret_volumes[0]["name"])
            .unwrap();
        assert_eq!(Some(s(&mount["mountPath"])), var("OMT_CERTS"));

        // The Secret is exactly the actor's folder.
        let secret = secrets.iter().find(|d| s(&d["metadata"]["name"]) == secret_name).unwrap();
        let name = format!("actor-{id}");
        let want: BTreeSet<String> =
            ["ca.pem".into(), format!("{name}.pem"), format!("{name}.key"), format!("{name}-zenoh.json5")]
                .into();
        assert_eq!(secret_keys(secret), want);
        let mounted = pods.path().join(&name);
        mount_secret(secret, &mounted);
        for file in &want {
            assert_eq!(read(&mounted.join(file)), holder(&name, file), "{secret_name}: {file}");
            let text = read(&mounted.join(file));
            assert!(!text.contains(ca_key.trim()), "{secret_name}: {file} holds the CA's key");
            for (other, key) in keys.iter().filter(|(other, _)| other != id) {
                assert!(!text.contains(key.trim()), "{secret_name}: {file} holds actor {other}'s key");
            }
        }
        // Its certificate is the actor's, signed by the CA, and its key is that certificate's.
        let pem = mounted.join(format!("{name}.pem")).display().to_string();
        let key = mounted.join(format!("{name}.key")).display().to_string();
        assert!(
            openssl(&["x509", "-noout", "-subject", "-in", &pem])
                .contains(&format!("CN = omt-actor-{id}.k8s-run")),
            "{pem}"
        );
        let ca = mounted.join("ca.pem").display().to_string();
        assert!(openssl(&["verify", "-CAfile", &ca, &pem]).contains("OK"));
        assert_eq!(
            openssl(&["x509", "-noout", "-pubkey", "-in", &pem]),
            openssl(&["pkey", "-pubout", "-in", &key])
        );
        let zenoh = read(&mounted.join(format!("{name}-zenoh.json5")));
        assert!(zenoh.contains(&format!("\"/etc/omt/certs/{name}.key\"")), "{zenoh}");

        // What actor.sh starts in that pod (the Secret's files at a folder of this machine).
        let _ = std::fs::remove_file(pods.path().join("starts.txt"));
        let mut cmd = Command::new("bash");
        cmd.arg(cluster().join("actor.sh")).env("OMT_RESTART_WAIT_MS", "10");
        for (n, v) in &env {
            cmd.env(n, v);
        }
        cmd.env("OMT_CONFIG", &config).env("OMT_CERTS", &mounted).env("OMT_BIN", &bin);
        let out = output_within(&mut cmd, 60, "actor.sh with a Job's environment");
        assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
        let starts = read(&pods.path().join("starts.txt"));
        assert_eq!(starts.lines().count(), 1, "{starts}");
        let want = format!(
            "--actor-id {id} --connect tls/omt-learner:7447 --zenoh-config {}/{name}-zenoh.json5",
            mounted.display()
        );
        assert!(starts.contains(&want), "{want} not in {starts}");
    }
    assert_eq!(
        ids,
        names(certs.path())
            .iter()
            .filter_map(|d| d.strip_prefix("actor-"))
            .map(String::from)
            .collect::<BTreeSet<String>>()
    );
}

/// actor-jobs.sh refuses what it cannot make Jobs of, naming the input and the fix, and prints nothing
/// then (so that a pipe into kubectl creates nothing).
#[test]
fn actor_jobs_sh_refuses_bad_input_naming_the_fix() {
    // A make-certs.sh folder of its own for each holder set.
    let certs_of = |holders: &[&str]| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().to_str().unwrap();
        let made = make_certs(&[&["--out", out, "--learner-host", "omt-learner"][..], holders].concat());
        assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
        dir
    };
    let hosts_only = certs_of(&["--host", "0:0-1"]);
    let elsewhere = certs_of(&["--actors", "1"]);
    let hosts = hosts_only.path().to_str().unwrap();
    let plain = elsewhere.path().to_str().unwrap();
    let missing = format!("{plain}/nothing");
    let missing = missing.as_str();
    let cases: Vec<(Vec<&str>, String)> = vec![
        (vec![], "give --actors N (the Jobs of actors 0 .. N-1) or --certs DIR".into()),
        (vec!["--actors"], "--actors needs a value (fix: --actors N".into()),
        (
            vec!["--actors", "four"],
            "--actors takes a number of actors, at least 1, not 'four' (fix: for example".into(),
        ),
        (vec!["--actors", "0"], "not '0' (fix:".into()),
        (vec!["--actors", "2", "--secrets"], "--secrets needs --certs DIR".into()),
        (vec!["--certs", missing], format!("--certs {missing} is not a folder (fix:")),
        (
            vec!["--certs", hosts],
            format!(
                "--certs {hosts} holds no actor-<id>/ folder; its host-<name>/ folders are for host routers"
            ),
        ),
        (
            vec!["--certs", plain, "--secrets"],
            format!("{plain}/actor-0/actor-0-zenoh.json5 does not name its key under /etc/omt/certs"),
        ),
        (vec!["--certs", plain], "(fix: make the actor folders with --cert-path /etc/omt/certs".into()),
    ];
    for (args, why) in cases {
        let out = actor_jobs(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(&why), "{args:?}: {why} not in {stderr}");
        assert!(stderr.contains("fix:") || args.is_empty(), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?} printed {}", String::from_utf8_lossy(&out.stdout));
    }
}

#[test]
fn the_slurm_script_is_a_requeueing_heterogeneous_job() {
    let text = read(&cluster().join("slurm.sbatch"));
    for needed in [
        "#SBATCH hetjob",
        "#SBATCH --signal=B:USR1@",
        "#SBATCH --requeue",
        "scontrol requeue",
        "scontrol show hostnames",
        "--het-group=0",
        "--het-group=1",
    ] {
        assert!(text.contains(needed), "slurm.sbatch lacks {needed:?}");
    }
    for script in ["deploy/cluster/learner.sh", "deploy/cluster/actor.sh"] {
        assert!(text.contains(script) && repo().join(script).exists(), "{script}");
    }
    let scripts = read(&cluster().join("learner.sh")) + &read(&cluster().join("actor.sh"));
    let read_vars = omt_vars(&scripts);
    for var in omt_vars(&text) {
        // The Slurm script's own settings (OMT_DOMAIN, OMT_ACTORS_PER_HOST) are read in it.
        let own = text.contains(&format!("${{{var}")) || text.contains(&format!("${var}"));
        assert!(read_vars.contains(&var) || own, "slurm.sbatch sets {var}, which nothing reads");
    }
    assert!(scripts.contains("SLURM_PROCID"), "actor.sh must read the Slurm task's index");
    omt_common::config::Config::load(&repo().join("config/cluster.toml")).unwrap_or_else(|e| panic!("{e}"));
}

fn make_certs(args: &[&str]) -> std::process::Output {
    output_within(Command::new("bash").arg(cluster().join("make-certs.sh")).args(args), 120, "make-certs.sh")
}

#[test]
fn make_certs_makes_verifiable_certificates_with_the_right_usages() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().to_str().unwrap();
    let out = make_certs(&[
        "--out",
        out_dir,
        "--learner-host",
        "10.0.0.1,learner.example",
        "--host",
        "0:0-3",
        "--host",
        "1:4,5",
        "--run",
        "r1",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let p = |f: &str| dir.path().join(f).display().to_string();
    let verify = output_within(
        Command::new("openssl").args([
            "verify",
            "-CAfile",
            &p("ca/ca.pem"),
            &p("learner/learner.pem"),
            &p("host-0/host-0.pem"),
            &p("host-1/host-1.pem"),
        ]),
        60,
        "openssl verify",
    );
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stdout));
    let text = |f: &str| {
        let o = output_within(
            Command::new("openssl").args(["x509", "-noout", "-text", "-in", &p(f)]),
            60,
            "openssl x509",
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let learner = text("learner/learner.pem");
    assert!(learner.contains("IP Address:10.0.0.1") && learner.contains("DNS:learner.example"), "{learner}");
    assert!(
        learner.contains("TLS Web Server Authentication") && learner.contains("CN = omt-learner"),
        "{learner}"
    );
    let host = text("host-1/host-1.pem");
    // The common name carries the run: another run's learner under the same CA does not list it.
    assert!(host.contains("TLS Web Client Authentication") && host.contains("CN = omt-host-1.r1"), "{host}");
    // The router serves the host's actors on tls/127.0.0.1 with the same certificate.
    assert!(
        host.contains("TLS Web Server Authentication") && host.contains("IP Address:127.0.0.1"),
        "{host}"
    );
    // The router's access control: the host's own certificate puts only under its ids, and only the
    // learner's certificate publishes weights through it.
    let router = read(&dir.path().join("host-1/host-1-zenoh.json5"));
    for want in [
        r#"{ id: "local", cert_common_names: ["omt-host-1.r1"] }"#,
        r#"{ id: "learner", cert_common_names: ["omt-learner"] }"#,
        r#"{ id: "own", permission: "allow", flows: ["ingress"], messages: ["put"], key_exprs: ["omt/r1/rollout/4", "omt/r1/stats/4", "omt/r1/rollout/5", "omt/r1/stats/5"] }"#,
        r#"listen_private_key: ""#,
        r#"default_permission: "deny""#,
    ] {
        assert!(router.contains(want), "{want} not in:\n{router}");
    }
    let actors = read(&dir.path().join("host-1/host-1-actors-zenoh.json5"));
    assert!(actors.contains("connect_certificate") && !actors.contains("access_control"), "{actors}");
    assert!(text("ca/ca.pem").contains("CA:TRUE") && text("ca/ca.pem").contains("Certificate Sign"));
    // The access list: host 1 puts only on its own actors' rollout and heartbeat keys.
    let acl = std::fs::read_to_string(dir.path().join("learner/learner-zenoh.json5")).unwrap();
    assert!(
        acl.contains(
            r#"key_exprs: ["omt/r1/rollout/4", "omt/r1/stats/4", "omt/r1/rollout/5", "omt/r1/stats/5"]"#
        ),
        "{acl}"
    );
    assert!(acl.contains(r#"default_permission: "deny""#) && acl.contains("enable_mtls: true"));
    assert!(!dir.path().join("ca/ca.srl").exists());
    let bad = make_certs(&["--out", &p("x"), "--learner-host", "h", "--host", "0:3-1"]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("backwards"));
}

/// The files of a folder, by name.
fn names(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()
}

/// Each holder's folder holds its own key and no other (no ca.key anywhere a task reads); adding a host
/// later keeps the earlier ones in the learner's access list; a name remade with other ids and another
/// run on the same folder are refused with the fix.
#[test]
fn make_certs_gives_each_holder_its_folder_and_adds_hosts_without_dropping_any() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().to_str().unwrap();
    let base = ["--out", out_dir, "--learner-host", "10.0.0.1", "--run", "r2"];
    let first = make_certs(&[&base[..], &["--host", "0:0-1", "--host", "1:2-3"]].concat());
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let host0 = names(&dir.path().join("host-0"));
    assert_eq!(
        host0,
        ["ca.pem", "host-0-actors-zenoh.json5", "host-0-zenoh.json5", "host-0.key", "host-0.pem"]
            .map(String::from)
            .into(),
        "the documented actor-host folder"
    );
    assert_eq!(
        names(&dir.path().join("learner")),
        ["ca.pem", "learner-zenoh.json5", "learner.key", "learner.pem"].map(String::from).into()
    );
    let zenoh0 = read(&dir.path().join("host-0/host-0-zenoh.json5"));
    assert!(zenoh0.contains(&format!("{out_dir}/host-0/host-0.key")), "{zenoh0}");
    let acl = || read(&dir.path().join("learner/learner-zenoh.json5"));
    let host0_key = read(&dir.path().join("host-0/host-0.key"));

    let added = make_certs(&[&base[..], &["--host", "2:4-5"]].concat());
    assert!(added.status.success(), "{}", String::from_utf8_lossy(&added.stderr));
    for cn in ["omt-host-0.r2", "omt-host-1.r2", "omt-host-2.r2"] {
        assert!(acl().contains(&format!(r#"cert_common_names: ["{cn}"]"#)), "{cn} not listed: {}", acl());
    }
    assert_eq!(read(&dir.path().join("host-0/host-0.key")), host0_key, "an earlier key was remade");
    // Repeating an earlier host with the same ids is a no-op.
    let again = make_certs(&[&base[..], &["--host", "0:0-1"]].concat());
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));

    let refused = |extra: &[&str], base: &[&str], why: &str| {
        let out = make_certs(&[base, extra].concat());
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success() && stderr.contains(why) && stderr.contains("fix:"), "{stderr}");
    };
    refused(&["--host", "0:0-2"], &base, "was made before");
    let other_run = ["--out", out_dir, "--learner-host", "10.0.0.1", "--run", "r3", "--host", "9:9"];
    refused(&[], &other_run, "was made for --run 'r2'");
}

/// A folder with a stand-in `omt-actor`: a script that appends its arguments to `starts.txt`, then
/// runs `body` (so that `actor.sh`'s supervision is tested without a model or a learner).
fn stub_actor(dir: &Path, body: &str) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let stub = bin.join("omt-actor");
    let log = dir.join("starts.txt");
    std::fs::write(&stub, format!("#!/usr/bin/env bash\necho \"$*\" >> {log:?}\n{body}\n")).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&stub, std::fs::Permissions::from_mode(0o755)).unwrap();
    bin
}

fn actor_sh(dir: &Path, bin: &Path, extra: &[&str]) -> Command {
    let config = dir.join("c.toml");
    std::fs::write(&config, "").unwrap();
    let mut cmd = Command::new("bash");
    cmd.arg(cluster().join("actor.sh"))
        .args(["--config", config.to_str().unwrap(), "--connect", "tcp/127.0.0.1:1"])
        .args(extra)
        .env("OMT_BIN", bin)
        .env("OMT_RESTART_WAIT_MS", "10");
    cmd
}

/// An actor that keeps crashing is restarted with a growing wait and the next incarnation each time,
/// then `actor.sh` gives up with a failure (so that Kubernetes and Slurm see one) after its budget.
#[test]
fn actor_sh_restarts_a_crashed_actor_then_fails_after_its_budget() {
    let dir = tempfile::tempdir().unwrap();
    let bin = stub_actor(dir.path(), "exit 1");
    let out = output_within(
        actor_sh(dir.path(), &bin, &["--actors", "1", "--first-id", "7"]).env("OMT_MAX_RESTARTS", "2"),
        60,
        "actor.sh with a crashing actor",
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let starts = read(&dir.path().join("starts.txt"));
    let incarnations: Vec<&str> =
        starts.lines().map(|l| l.rsplit("--incarnation ").next().unwrap()).collect();
    assert_eq!(incarnations, ["0", "1", "2"], "{starts}");
    assert!(starts.lines().all(|l| l.contains("--actor-id 7")), "{starts}");
    assert!(stderr.contains("giving up") && stderr.contains("restarting in 0.020 s"), "{stderr}");
}

/// One crash is survived (the actor runs again), a finished actor is not restarted, and a host whose
/// actors all finish exits 0.
#[test]
fn actor_sh_survives_one_crash_and_exits_0_when_its_actors_finish() {
    let dir = tempfile::tempdir().unwrap();
    // The first start of each actor crashes; the second finishes.
    let bin = stub_actor(dir.path(), "[[ \"$*\" == *'--incarnation 0'* ]] && exit 3; exit 0");
    let out =
        output_within(&mut actor_sh(dir.path(), &bin, &["--actors", "2"]), 60, "actor.sh with one crash");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let starts = read(&dir.path().join("starts.txt"));
    assert_eq!(starts.lines().count(), 4, "{starts}");
    assert!(
        stderr.contains("actor 1 exited with status 3") && stderr.contains("actor 1 finished"),
        "{stderr}"
    );
}

/// SIGTERM (Kubernetes deleting the pod, Slurm's end of the job) stops every actor and exits 0: a
/// stop is not a failure.
#[test]
fn actor_sh_stops_its_actors_on_sigterm_and_exits_0() {
    use omt_tests::process::{exit_within, signal, wait_until};
    let dir = tempfile::tempdir().unwrap();
    let bin = stub_actor(dir.path(), "exec sleep 60");
    let starts = dir.path().join("starts.txt");
    let mut child = actor_sh(dir.path(), &bin, &["--actors", "2"])
        .stdin(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_until(30, "both stand-in actors started", || {
        (std::fs::read_to_string(&starts).unwrap_or_default().lines().count() == 2).then_some(())
    });
    signal(child.id(), "TERM");
    let status = exit_within(&mut child, 20).expect("actor.sh did not stop within 20 s of SIGTERM");
    assert_eq!(status.code(), Some(0), "{status}");
    assert_eq!(read(&starts).lines().count(), 2, "a stopped actor was restarted");
}

/// With `--host-router --certs`, the router listens on TLS on loopback with the host's Zenoh config and
/// the actors connect there with the host's certificate (its actors' config); without certificates the
/// loopback listener is plain TCP, and `--insecure` reaches every process.
#[test]
fn actor_sh_puts_the_host_router_behind_the_host_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    let made = make_certs(&[
        "--out",
        certs.to_str().unwrap(),
        "--learner-host",
        "10.0.0.1",
        "--host",
        "0:0-1",
        "--run",
        "r4",
    ]);
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let bin = stub_actor(dir.path(), "exit 0");
    let host0 = certs.join("host-0");
    let run = |extra: &[&str]| {
        let _ = std::fs::remove_file(dir.path().join("starts.txt"));
        let out = output_within(
            &mut actor_sh(dir.path(), &bin, &[&["--host-router", "--actors", "2"][..], extra].concat()),
            60,
            "actor.sh --host-router",
        );
        assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
        read(&dir.path().join("starts.txt"))
    };
    let starts = run(&["--certs", host0.to_str().unwrap()]);
    let router = starts.lines().find(|l| l.contains("--host-router")).unwrap();
    assert!(
        router.contains("--listen tls/127.0.0.1:7448")
            && router.contains(&format!("--zenoh-config {}/host-0-zenoh.json5", host0.display())),
        "{router}"
    );
    let actors: Vec<&str> = starts.lines().filter(|l| l.contains("--actor-id")).collect();
    assert_eq!(actors.len(), 2, "{starts}");
    for a in &actors {
        assert!(
            a.contains("--connect tls/127.0.0.1:7448")
                && a.contains(&format!("--zenoh-config {}/host-0-actors-zenoh.json5", host0.display()))
                && !a.contains("--insecure"),
            "{a}"
        );
    }
    let plain = run(&["--insecure"]);
    assert!(plain.lines().all(|l| l.contains("--insecure") && l.contains("tcp/127.0.0.1:7448")), "{plain}");
}
