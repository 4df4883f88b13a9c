//! The learner's end of the Zenoh transport: opening its session from the typed config, the inbox
//! that receives every actor's rollout payloads, and the actors' heartbeats.
//!
//! The session config is the actors' (`omt_actor::net::session_config`, from
//! `omt_common::config::ZenohConfig::session_config`), so every process opens its session the same
//! way; what is left here is one `zenoh::open` call. Payloads are handed on as raw bytes:
//! decoding, validation and counting happen in [`crate::train::accounting`], in one place.

use std::sync::{Arc, Mutex};

use omt_common::config::{Role, ZenohConfig};
use omt_common::wire::{keys, Codec, Sender, Stats};
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Session;

use crate::train::accounting::{ActorReports, ActorTotals};
use crate::train::identity::Origin;
use crate::train::liveness::Heard;

/// A Zenoh operation of the learner failed.
#[derive(Debug, thiserror::Error)]
#[error(
    "zenoh: {what}: {detail} (fix: check the `zenoh` section of the config: endpoints, ports in use, mode)"
)]
pub struct NetError {
    /// What the learner was doing.
    pub what: String,
    /// Zenoh's message.
    pub detail: String,
}

/// Maps a Zenoh error to a [`NetError`] that says what was being done.
pub fn net_err(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetError {
    let what = what.into();
    move |e| NetError { what, detail: e.to_string() }
}

/// The Zenoh config of `role`'s session, reassembling messages of at most `max_receive_bytes`: the one
/// the actors build ([`omt_actor::net::session_config`]: the role's `config_file` with omt's settings
/// merged on, checked by Zenoh), its failure as the learner's [`NetError`].
pub fn session_config(
    z: &ZenohConfig,
    role: Role,
    max_receive_bytes: u64,
) -> Result<zenoh::Config, NetError> {
    omt_actor::net::session_config(z, role, max_receive_bytes).map_err(|e| match e {
        omt_actor::net::NetError::Zenoh { what, detail } => NetError { what, detail },
        other => NetError { what: "building the Zenoh config".into(), detail: other.to_string() },
    })
}

/// Opens the learner's session: its listen endpoints, multicast scouting as configured, the large
/// receive buffer, what its Zenoh config file adds (TLS, access control); messages up to
/// `zenoh.max_message_bytes` are reassembled.
pub async fn open_session(z: &ZenohConfig) -> Result<Session, NetError> {
    open_session_receiving(z, z.max_message_bytes).await
}

/// [`open_session`] reassembling messages of at most `max_receive_bytes` (the run's largest rollouts,
/// `Limits::max_bytes`): a larger payload is dropped by Zenoh before it is buffered whole.
pub async fn open_session_receiving(z: &ZenohConfig, max_receive_bytes: u64) -> Result<Session, NetError> {
    let config = session_config(z, Role::Learner, max_receive_bytes)?;
    zenoh::open(config).await.map_err(net_err("opening the learner session"))
}

/// Whether Zenoh endpoint `endpoint` (`<proto>/<host>:<port>`, perhaps with `?metadata` or `#config`)
/// names a loopback address.
pub fn is_loopback(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let address = address.split(['?', '#']).next().unwrap_or(address);
    let host = address.rsplit_once(':').map_or(address, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Whether endpoint `endpoint`'s own options (`...#key=value;...`, which Zenoh lets override the link's
/// config) leave its TLS client certificates alone: any option on the certificate, key, CA or mTLS keys
/// other than `enable_mtls=true` could turn them off for that endpoint.
fn options_keep_mtls(endpoint: &str) -> bool {
    let Some((_, options)) = endpoint.split_once('#') else { return true };
    options.split(';').filter(|kv| !kv.is_empty()).all(|kv| {
        let (key, value) = kv.split_once('=').unwrap_or((kv, ""));
        let security =
            ["mtls", "certificate", "private_key", "root_ca", "verify"].iter().any(|k| key.contains(k));
        !security || (key == "enable_mtls" && value == "true")
    })
}

/// Refuses a learner that would listen on a non-loopback address without TLS client certificates
/// (a `tls/` endpoint, and `enable_mtls`, a listen certificate and a root CA in its Zenoh config file):
/// anyone who reaches such a port could publish the rollouts it trains on and the weights actors load.
/// `insecure` (`--insecure`) turns the refusal into a warning. A TLS learner without `access_control`
/// is warned about: any holder of a certificate of the CA may then publish weights.
pub fn check_listen_security(z: &ZenohConfig, insecure: bool) -> Result<(), NetError> {
    let exposed: Vec<&String> = z.learner.listen.iter().filter(|e| !is_loopback(e)).collect();
    if exposed.is_empty() {
        return Ok(());
    }
    // Only the TLS keys are read: the receive limit does not matter here.
    let config = session_config(z, Role::Learner, z.max_message_bytes)?;
    let set = |key: &str| config.get_json(key).is_ok_and(|v| v != "null" && v != "false");
    let mtls = set("transport/link/tls/enable_mtls")
        && set("transport/link/tls/listen_certificate")
        && set("transport/link/tls/listen_private_key")
        && set("transport/link/tls/root_ca_certificate");
    let plain: Vec<&&String> =
        exposed.iter().filter(|e| !(e.starts_with("tls/") && mtls && options_keep_mtls(e))).collect();
    if !plain.is_empty() {
        let what = format!("listening on {plain:?} without TLS client certificates");
        if !insecure {
            return Err(NetError {
                what,
                detail: "anyone who reaches the port could publish rollouts and weights and read the model \
                         (fix: listen on tls/... with a Zenoh config file that sets transport.link.tls \
                         (root_ca_certificate, listen_certificate, listen_private_key, enable_mtls: true), \
                         docs/cluster.md; or pass --insecure on a trusted network)"
                    .into(),
            });
        }
        tracing::warn!("--insecure: {what}: anyone who reaches the port can publish rollouts and weights");
    }
    if mtls && !set("access_control/enabled") {
        tracing::warn!(
            "TLS without access_control in the learner's Zenoh config: any holder of a certificate of this \
             CA may publish weights and pause actors (docs/cluster.md, deploy/cluster/make-certs.sh)"
        );
    }
    Ok(())
}

/// A received sample's payload and the actor id its key names.
fn received(s: &Sample) -> (Origin, Vec<u8>) {
    (Origin::Key(keys::actor_of(s.key_expr().as_str())), s.payload().to_bytes().into_owned())
}

/// Receives the rollout payloads of every actor of a run (`omt/<run>/rollout/*`).
pub struct RolloutInbox {
    sub: Subscriber<FifoChannelHandler<Sample>>,
}

impl RolloutInbox {
    /// Subscribes to run `run`'s rollouts, buffering up to `capacity` payloads; when full, Zenoh holds
    /// further deliveries back rather than dropping them (actors publish with `Block`).
    pub async fn declare(session: &Session, run: &str, capacity: usize) -> Result<RolloutInbox, NetError> {
        let key = keys::rollouts(run);
        let sub = session
            .declare_subscriber(&key)
            .with(FifoChannel::new(capacity.max(1)))
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(RolloutInbox { sub })
    }

    /// The next payload, with the key it came on; `None` once the session is closed.
    pub async fn recv(&self) -> Option<(Origin, Vec<u8>)> {
        self.sub.recv_async().await.ok().map(|s| received(&s))
    }

    /// A payload that has already arrived, without waiting.
    pub fn try_recv(&self) -> Option<(Origin, Vec<u8>)> {
        self.sub.try_recv().ok().flatten().map(|s| received(&s))
    }
}

/// The actors' heartbeats (`omt/<run>/stats`), folded into [`ActorReports`] as they arrive; payloads
/// that do not decode as a heartbeat of this run are ignored (they are reports, not rollouts).
pub struct ActorStatsInbox {
    _sub: Subscriber<()>,
    reports: Arc<Mutex<ActorReports>>,
}

impl ActorStatsInbox {
    /// Subscribes to the heartbeats of `codec`'s run; each actor heartbeat is a sign of life in `heard`.
    pub async fn declare(
        session: &Session,
        codec: Codec,
        heard: Arc<Heard>,
    ) -> Result<ActorStatsInbox, NetError> {
        let key = keys::all_stats(codec.run());
        let reports = Arc::new(Mutex::new(ActorReports::default()));
        let shared = reports.clone();
        let sub = session
            .declare_subscriber(&key)
            .callback(move |sample: Sample| {
                if let Ok(stats) = codec.decode::<Stats>(&sample.payload().to_bytes()) {
                    if matches!(stats.sender, Sender::Actor(_)) {
                        heard.hear();
                    }
                    let key_actor = keys::actor_of(sample.key_expr().as_str());
                    shared.lock().unwrap_or_else(|p| p.into_inner()).record(key_actor, &stats);
                }
            })
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(ActorStatsInbox { _sub: sub, reports })
    }

    /// The actors' totals heard so far.
    pub fn totals(&self) -> ActorTotals {
        self.reports.lock().unwrap_or_else(|p| p.into_inner()).totals()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Zenoh's config rejects fields it does not know; the error names our file and Zenoh's key.
    #[test]
    fn unknown_zenoh_keys_fail_with_the_file_and_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner-zenoh.json5");
        std::fs::write(&path, "{ transport: { link: { tls: { root_ca_certificat: \"ca.pem\" } } } }")
            .unwrap();
        let mut z = ZenohConfig::default();
        z.learner.config_file = path;
        let e = session_config(&z, Role::Learner, z.max_message_bytes).unwrap_err().to_string();
        assert!(e.contains("learner-zenoh.json5") && e.contains("root_ca_certificat"), "{e}");
        std::fs::write(&z.learner.config_file, "{ acces_control: { enabled: true } }").unwrap();
        let e = session_config(&z, Role::Learner, z.max_message_bytes).unwrap_err().to_string();
        assert!(e.contains("learner-zenoh.json5") && e.contains("acces_control"), "{e}");
        // A known key with omt's settings merged on is a valid Zenoh config.
        std::fs::write(&z.learner.config_file, "{ transport: { link: { tx: { lease: 10000 } } } }").unwrap();
        let config = session_config(&z, Role::Learner, z.max_message_bytes).unwrap();
        assert_eq!(config.get_json("transport/link/tx/lease").unwrap(), "10000");
        assert_eq!(config.get_json("mode").unwrap(), "\"router\"");
    }

    #[test]
    fn loopback_endpoints() {
        for e in ["tcp/127.0.0.1:7447", "tls/localhost:7447", "tcp/[::1]:7447", "tcp/127.0.0.2:1#iface=lo"] {
            assert!(is_loopback(e), "{e}");
        }
        for e in ["tcp/0.0.0.0:7447", "tls/[::]:7447", "tls/10.0.0.1:7447", "tcp/learner.example:7447"] {
            assert!(!is_loopback(e), "{e}");
        }
    }

    #[test]
    fn a_non_loopback_learner_needs_tls_client_certificates_or_insecure() {
        let mut z = ZenohConfig::default();
        check_listen_security(&z, false).unwrap();
        z.learner.listen = vec!["tcp/0.0.0.0:7447".into()];
        let e = check_listen_security(&z, false).unwrap_err().to_string();
        assert!(
            e.contains("tcp/0.0.0.0:7447") && e.contains("--insecure") && e.contains("enable_mtls"),
            "{e}"
        );
        check_listen_security(&z, true).unwrap();
        // TLS without client certificates is not enough.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("zenoh.json5");
        z.learner.listen = vec!["tls/0.0.0.0:7447".into()];
        z.learner.config_file = file.clone();
        let tls =
            r#"root_ca_certificate: "ca.pem", listen_certificate: "l.pem", listen_private_key: "l.key""#;
        std::fs::write(&file, format!("{{ transport: {{ link: {{ tls: {{ {tls} }} }} }} }}")).unwrap();
        assert!(check_listen_security(&z, false).is_err());
        std::fs::write(
            &file,
            format!("{{ transport: {{ link: {{ tls: {{ {tls}, enable_mtls: true }} }} }} }}"),
        )
        .unwrap();
        check_listen_security(&z, false).unwrap();
        // The endpoint's own options override the file's: turning mTLS off there is plain too.
        for off in
            ["tls/0.0.0.0:7447#enable_mtls=false", "tls/0.0.0.0:7447#root_ca_certificate=/tmp/other.pem"]
        {
            z.learner.listen = vec![off.into()];
            let e = check_listen_security(&z, false).unwrap_err().to_string();
            assert!(e.contains(off), "{e}");
        }
        z.learner.listen = vec!["tls/0.0.0.0:7447#enable_mtls=true;so_sndbuf=65536".into()];
        check_listen_security(&z, false).unwrap();
    }
}
