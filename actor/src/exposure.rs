//! Which listeners of an omt process others may reach without a certificate, and the refusal of them.
//!
//! Every omt process that listens (the learner, a host router, an actor in peer mode) lets whoever
//! connects publish on the run's keys, so a listener must demand a client certificate signed by the
//! cluster's CA wherever someone other than the run's own processes can reach it: a `tls/` endpoint whose
//! Zenoh config sets the listen certificate, its key, the root CA and `enable_mtls: true`, with none of
//! them turned off by the endpoint's own `#key=value` options (which Zenoh lets override the file). For
//! the learner and peer actors that is any non-loopback address. A host router's listener is reached from
//! its own host by the host's actors, and on a shared node also by every other local user, so it needs
//! client certificates on loopback too. `--insecure` turns each refusal into a warning, for a trusted
//! network or a machine of one user.

use omt_common::config::{Role, ZenohConfig};

use crate::net::{session_config, NetError};

/// Whether Zenoh endpoint `endpoint` (`<proto>/<host>:<port>`, perhaps with `?metadata` or `#config`)
/// names a loopback address.
pub fn is_loopback(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let address = address.split(['?', '#']).next().unwrap_or(address);
    let host = address.rsplit_once(':').map_or(address, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Whether endpoint `endpoint`'s own options (`...#key=value;...`) leave its TLS client certificates
/// alone: any option on the certificate, key, CA or mTLS keys other than `enable_mtls=true` could turn
/// them off for that endpoint.
fn options_keep_mtls(endpoint: &str) -> bool {
    let Some((_, options)) = endpoint.split_once('#') else { return true };
    options.split(';').filter(|kv| !kv.is_empty()).all(|kv| {
        let (key, value) = kv.split_once('=').unwrap_or((kv, ""));
        let security =
            ["mtls", "certificate", "private_key", "root_ca", "verify"].iter().any(|k| key.contains(k));
        !security || (key == "enable_mtls" && value == "true")
    })
}

/// What `role`'s listener without client certificates exposes, for the error, and the fix.
fn stakes(role: Role) -> (&'static str, &'static str) {
    match role {
        Role::Learner => (
            "anyone who reaches the port could publish rollouts and weights and read the model",
            "listen on tls/... with a Zenoh config file that sets transport.link.tls (root_ca_certificate, \
             listen_certificate, listen_private_key, enable_mtls: true), docs/cluster.md",
        ),
        Role::HostRouter => (
            "any user of this host (and anyone who reaches the port) could pause this host's actors, feed \
             them weights and read its rollouts",
            "listen on tls/127.0.0.1:7448 with the host router's Zenoh config from deploy/cluster/\
             make-certs.sh --host (deploy/cluster/actor.sh --certs does both), docs/cluster.md",
        ),
        Role::Actor => (
            "anyone who reaches the port could feed this actor weights and pause it",
            "connect as a client (zenoh.actor.mode = \"client\", no zenoh.actor.listen), or listen on tls/... \
             with a Zenoh config file that sets transport.link.tls (root_ca_certificate, listen_certificate, \
             listen_private_key, enable_mtls: true), docs/cluster.md",
        ),
    }
}

/// Refuses `role`'s session when it would listen without TLS client certificates where others can
/// reach it (see the module's opening paragraph); `insecure` (`--insecure`) turns the refusal into a
/// warning. A listener with client certificates but no `access_control` is warned about: any holder of
/// a certificate of the CA may then publish weights through it.
pub fn check_listen_security(z: &ZenohConfig, role: Role, insecure: bool) -> Result<(), NetError> {
    let exposed: Vec<&String> =
        z.role(role).listen.iter().filter(|e| role == Role::HostRouter || !is_loopback(e)).collect();
    if exposed.is_empty() {
        return Ok(());
    }
    // Only the TLS keys are read: the receive limit does not matter here.
    let config = session_config(z, role, z.max_message_bytes)?;
    let set = |key: &str| config.get_json(key).is_ok_and(|v| v != "null" && v != "false");
    let mtls = set("transport/link/tls/enable_mtls")
        && set("transport/link/tls/listen_certificate")
        && set("transport/link/tls/listen_private_key")
        && set("transport/link/tls/root_ca_certificate");
    let plain: Vec<&&String> =
        exposed.iter().filter(|e| !(e.starts_with("tls/") && mtls && options_keep_mtls(e))).collect();
    let name = role.name().replace('_', " ");
    if !plain.is_empty() {
        let what = format!("the {name} listening on {plain:?} without TLS client certificates");
        let (risk, fix) = stakes(role);
        if !insecure {
            return Err(NetError::Zenoh {
                what,
                detail: format!("{risk} (fix: {fix}; or pass --insecure on a trusted network)"),
            });
        }
        tracing::warn!("--insecure: {what}: {risk}");
    }
    if mtls && !set("access_control/enabled") {
        tracing::warn!(
            "TLS without access_control in the {name}'s Zenoh config: any holder of a certificate of this \
             CA may publish weights and pause actors through it (docs/cluster.md, deploy/cluster/make-certs.sh)"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_endpoints() {
        for e in ["tcp/127.0.0.1:7447", "tls/localhost:7447", "tcp/[::1]:7447", "tcp/127.0.0.2:1#iface=lo"] {
            assert!(is_loopback(e), "{e}");
        }
        for e in ["tcp/0.0.0.0:7447", "tls/[::]:7447", "tls/10.0.0.1:7447", "tcp/learner.example:7447"] {
            assert!(!is_loopback(e), "{e}");
        }
    }

    /// A Zenoh config file in `dir` with the listen certificate, key and CA, and `extra` TLS settings.
    fn tls_file(dir: &std::path::Path, extra: &str) -> std::path::PathBuf {
        let file = dir.join("zenoh.json5");
        let tls =
            r#"root_ca_certificate: "ca.pem", listen_certificate: "l.pem", listen_private_key: "l.key""#;
        std::fs::write(&file, format!("{{ transport: {{ link: {{ tls: {{ {tls}{extra} }} }} }} }}")).unwrap();
        file
    }

    #[test]
    fn a_non_loopback_learner_needs_tls_client_certificates_or_insecure() {
        let mut z = ZenohConfig::default();
        check_listen_security(&z, Role::Learner, false).unwrap();
        z.learner.listen = vec!["tcp/0.0.0.0:7447".into()];
        let e = check_listen_security(&z, Role::Learner, false).unwrap_err().to_string();
        assert!(
            e.contains("tcp/0.0.0.0:7447") && e.contains("--insecure") && e.contains("enable_mtls"),
            "{e}"
        );
        check_listen_security(&z, Role::Learner, true).unwrap();
        // TLS without client certificates is not enough.
        let dir = tempfile::tempdir().unwrap();
        z.learner.listen = vec!["tls/0.0.0.0:7447".into()];
        z.learner.config_file = tls_file(dir.path(), "");
        assert!(check_listen_security(&z, Role::Learner, false).is_err());
        z.learner.config_file = tls_file(dir.path(), ", enable_mtls: true");
        check_listen_security(&z, Role::Learner, false).unwrap();
        // The endpoint's own options override the file's: turning mTLS off there is plain too.
        for off in
            ["tls/0.0.0.0:7447#enable_mtls=false", "tls/0.0.0.0:7447#root_ca_certificate=/tmp/other.pem"]
        {
            z.learner.listen = vec![off.into()];
            let e = check_listen_security(&z, Role::Learner, false).unwrap_err().to_string();
            assert!(e.contains(off), "{e}");
        }
        z.learner.listen = vec!["tls/0.0.0.0:7447#enable_mtls=true;so_sndbuf=65536".into()];
        check_listen_security(&z, Role::Learner, false).unwrap();
    }

    /// A host router's listener is the host's local gateway: plain TCP is refused even on loopback, and
    /// the error names the endpoint and make-certs.sh's host config as the fix.
    #[test]
    fn a_host_router_needs_client_certificates_even_on_loopback() {
        let mut z = ZenohConfig::default();
        for plain in ["tcp/127.0.0.1:7448", "tcp/0.0.0.0:7448", "tls/127.0.0.1:7448#enable_mtls=false"] {
            z.host_router.listen = vec![plain.into()];
            let e = check_listen_security(&z, Role::HostRouter, false).unwrap_err().to_string();
            assert!(
                e.contains(plain) && e.contains("make-certs.sh --host") && e.contains("--insecure"),
                "{e}"
            );
            check_listen_security(&z, Role::HostRouter, true).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        z.host_router.config_file = tls_file(dir.path(), ", enable_mtls: true");
        // The router's config also connects to the learner; the merged config must stay valid.
        z.host_router.listen = vec!["tls/127.0.0.1:7448".into()];
        check_listen_security(&z, Role::HostRouter, false).unwrap();
        z.host_router.config_file = tls_file(dir.path(), "");
        assert!(check_listen_security(&z, Role::HostRouter, false).is_err());
    }

    /// An actor that listens (peer mode) is refused on a non-loopback address without client
    /// certificates; a client actor, or a peer on loopback, passes.
    #[test]
    fn a_listening_actor_needs_client_certificates_off_loopback() {
        let mut z = ZenohConfig::default();
        check_listen_security(&z, Role::Actor, false).unwrap();
        z.actor.mode = omt_common::config::ZenohMode::Peer;
        z.actor.listen = vec!["tcp/127.0.0.1:7449".into()];
        check_listen_security(&z, Role::Actor, false).unwrap();
        for plain in ["tcp/0.0.0.0:7449", "tls/10.0.0.2:7449#enable_mtls=false"] {
            z.actor.listen = vec![plain.into()];
            let e = check_listen_security(&z, Role::Actor, false).unwrap_err().to_string();
            assert!(e.contains(plain) && e.contains("zenoh.actor.mode") && e.contains("--insecure"), "{e}");
            check_listen_security(&z, Role::Actor, true).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        z.actor.config_file = tls_file(dir.path(), ", enable_mtls: true");
        z.actor.listen = vec!["tls/0.0.0.0:7449".into()];
        check_listen_security(&z, Role::Actor, false).unwrap();
    }
}
