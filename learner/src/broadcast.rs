//! Weight broadcast: every new version goes out once on `omt/<run>/weights` with
//! `CongestionControl::Block` (multi-megabyte messages are lost under Zenoh's default `Drop`), and the
//! latest encoded version is kept for the queryable `omt/<run>/weights/latest`, which answers actors that
//! join late or reconnect, so none waits for the next broadcast.

use std::sync::{Arc, Mutex};

use omt_common::wire::{keys, Codec, Weights};
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::Session;

use crate::net::{net_err, NetError};

/// The latest encoded weights and their version.
type Latest = Arc<Mutex<Option<(u64, Arc<Vec<u8>>)>>>;

/// Publishes weight versions and serves the latest one.
pub struct Broadcaster {
    publisher: Publisher<'static>,
    latest: Latest,
    codec: Codec,
    server: tokio::task::JoinHandle<()>,
}

impl Broadcaster {
    /// Declares the publisher and the queryable of `codec`'s run. Must run inside a tokio runtime (the
    /// queryable is served by a task).
    pub async fn declare(session: &Session, codec: Codec) -> Result<Broadcaster, NetError> {
        let run = codec.run().to_owned();
        let key = keys::weights(&run);
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(net_err(format!("declaring the publisher of {key}")))?;
        let latest_key = keys::weights_latest(&run);
        let queryable = session
            .declare_queryable(latest_key.clone())
            .await
            .map_err(net_err(format!("declaring the queryable {latest_key}")))?;
        let latest: Latest = Arc::new(Mutex::new(None));
        let served = latest.clone();
        let server = tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                // A poisoned lock only means a publisher thread panicked; the bytes inside are whole.
                let current = served.lock().unwrap_or_else(|p| p.into_inner()).clone();
                let sent = match current {
                    Some((_, bytes)) => query.reply(latest_key.clone(), bytes.as_slice()).await,
                    None => query.reply_err("no weights published yet").await,
                };
                if let Err(e) = sent {
                    tracing::warn!("answering a query for the latest weights: {e}");
                }
            }
        });
        Ok(Broadcaster { publisher, latest, codec, server })
    }

    /// Encodes `weights`, makes them the answer of the queryable, and publishes them (blocking under
    /// congestion rather than dropping). Returns the encoded size in bytes.
    pub async fn publish(&self, weights: &Weights) -> Result<usize, NetError> {
        let bytes = self.codec.encode(weights).map_err(|e| NetError {
            what: format!("encoding weights version {}", weights.version),
            detail: e.to_string(),
        })?;
        let len = bytes.len();
        let bytes = Arc::new(bytes);
        *self.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some((weights.version, bytes.clone()));
        self.publisher
            .put(bytes.as_slice())
            .await
            .map_err(net_err(format!("publishing weights version {}", weights.version)))?;
        Ok(len)
    }

    /// Version the queryable currently serves.
    pub fn latest_version(&self) -> Option<u64> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|(v, _)| *v)
    }
}

impl Drop for Broadcaster {
    fn drop(&mut self) {
        self.server.abort();
    }
}
