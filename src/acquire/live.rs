//! `acquire --live`: the run's topics served over the Foxglove WebSocket protocol (the
//! `foxglove` crate's server) while the MCAP is written, so a Foxglove app (Open connection →
//! Foxglove WebSocket) watches the loop as it runs. The crate's server negotiates the protocol's
//! current name, `foxglove.sdk.v1` (the same messages as `foxglove.websocket.v1`; a client that
//! offers only the old name gets HTTP 400: current Foxglove and Lichtblick offer the new one).
//!
//! Every topic of [`topics::TOPICS`] is advertised at start with the schema the MCAP carries
//! (Foxglove protobuf descriptors, our JSON schemas). The log writer thread ([`super::RunLogger`])
//! hands each message it writes to the file to [`LiveServer`] as well; a message is only encoded
//! when a client subscribed to its topic. The server's per-client queues are lossy: a slow client
//! loses messages, and one that disconnects is dropped; neither ever blocks the writer (or the
//! loop). A client that subscribes to `/scene` mid-episode is sent the episode's scene (heart,
//! reference plane) at once.

use crate::logs::topics::{self, Encoding};
use anyhow::{bail, Context as _, Result};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Context, Encode, PartialMetadata, RawChannel, Schema, SinkId, WebSocketServerHandle};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

/// How long the end of a run waits for the live clients to close.
const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(2);

/// Default address of `--live`.
pub const DEFAULT_LIVE_ADDR: &str = "127.0.0.1:8765";

/// The Foxglove protobuf schema of a message type named in the topic table.
fn proto_schema(name: &str) -> Option<Schema> {
    use foxglove::messages::{FrameTransform, ImageAnnotations, Log, PoseInFrame, RawImage, SceneUpdate};
    let schemas = [
        RawImage::get_schema(),
        ImageAnnotations::get_schema(),
        FrameTransform::get_schema(),
        PoseInFrame::get_schema(),
        SceneUpdate::get_schema(),
        Log::get_schema(),
    ];
    schemas.into_iter().flatten().find(|s| s.name == name)
}

/// Remembers the clients that subscribed to `/scene` until the writer serves them.
#[derive(Default)]
struct Listener {
    scene_subscribers: Mutex<Vec<SinkId>>,
}

impl ServerListener for Listener {
    fn on_subscribe(&self, client: Client, channel: ChannelView) {
        if channel.topic() == topics::SCENE {
            if let Some(id) = client.sink_id() {
                self.scene_subscribers
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(id);
            }
        }
    }
}

/// A Foxglove WebSocket server with one channel per usview topic.
pub struct LiveServer {
    /// The server and the channels hold the context weakly: it lives here.
    _ctx: Arc<Context>,
    handle: Option<WebSocketServerHandle>,
    channels: HashMap<&'static str, Arc<RawChannel>>,
    listener: Arc<Listener>,
    addr: SocketAddr,
    buf: Vec<u8>,
}

/// `HOST:PORT` of `--live` (`[::1]:PORT` for IPv6); port 0 picks a free port.
fn parse_addr(addr: &str) -> Result<(String, u16)> {
    let Some((host, port)) = addr.rsplit_once(':') else {
        bail!("--live {addr}: expected HOST:PORT, e.g. {DEFAULT_LIVE_ADDR}");
    };
    let Ok(port) = port.parse::<u16>() else {
        bail!("--live {addr}: bad port {port:?} (0-65535)");
    };
    if host.is_empty() {
        bail!("--live {addr}: no host (e.g. 127.0.0.1:{port}, or 0.0.0.0:{port} for every interface)");
    }
    Ok((host.to_string(), port))
}

impl LiveServer {
    /// Listen on `addr` (`HOST:PORT`) and advertise every topic. A port in use or an address
    /// that cannot be bound is a one-line error.
    pub fn start(addr: &str) -> Result<Self> {
        let (host, port) = parse_addr(addr)?;
        let ctx = Context::new();
        let mut channels = HashMap::new();
        for t in topics::TOPICS.iter() {
            let (schema, encoding) = match t.encoding {
                Encoding::Protobuf(name) => match proto_schema(name) {
                    Some(s) => (s, "protobuf"),
                    None => bail!("live: no Foxglove schema {name} for {}", t.topic),
                },
                Encoding::Json { schema_name, schema } => (
                    Schema::new(schema_name, "jsonschema", schema.as_bytes().to_vec()),
                    "json",
                ),
            };
            let ch = ctx
                .channel_builder(t.topic)
                .message_encoding(encoding)
                .schema(schema)
                .build_raw()
                .with_context(|| format!("live: channel {}", t.topic))?;
            channels.insert(t.topic, ch);
        }
        let listener = Arc::new(Listener::default());
        let handle = ctx
            .websocket_server()
            .name(format!("usview acquire {}", env!("CARGO_PKG_VERSION")))
            .bind(host, port)
            .listener(listener.clone())
            .start_blocking();
        let handle = match handle {
            Ok(h) => h,
            Err(foxglove::FoxgloveError::Bind(e)) => bail!("--live {addr}: cannot listen there ({e})"),
            Err(e) => bail!("--live {addr}: {e}"),
        };
        let ip = match addr.rsplit_once(':') {
            Some((h, _)) => h.trim_start_matches('[').trim_end_matches(']').parse().ok(),
            None => None,
        };
        let addr = SocketAddr::new(ip.unwrap_or([127, 0, 0, 1].into()), handle.port());
        Ok(Self {
            _ctx: ctx,
            handle: Some(handle),
            channels,
            listener,
            addr,
            buf: Vec::new(),
        })
    }

    /// The address the server listens on (the actual port when `--live HOST:0`).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://HOST:PORT`, what a Foxglove app opens.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// Whether a client subscribed to `topic`.
    pub fn wants(&self, topic: &str) -> bool {
        self.channels.get(topic).is_some_and(|c| c.has_sinks())
    }

    /// Publish an encoded message on `topic` (to one client with `sink`).
    pub fn publish_raw(&self, topic: &str, log_time_ns: u64, data: &[u8], sink: Option<SinkId>) {
        if let Some(c) = self.channels.get(topic) {
            c.log_with_meta_to_sink(data, PartialMetadata::with_log_time(log_time_ns), sink);
        }
    }

    /// Encode and publish a protobuf message, when someone listens.
    pub fn publish_proto<M: Encode>(&mut self, topic: &str, log_time_ns: u64, msg: &M, sink: Option<SinkId>) {
        if !self.wants(topic) {
            return;
        }
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        if msg.encode(&mut buf).is_ok() {
            self.publish_raw(topic, log_time_ns, &buf, sink);
        }
        self.buf = buf;
    }

    /// Encode and publish a JSON record, when someone listens.
    pub fn publish_json<T: serde::Serialize>(&mut self, topic: &str, log_time_ns: u64, value: &T) {
        if !self.wants(topic) {
            return;
        }
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        if serde_json::to_writer(&mut buf, value).is_ok() {
            self.publish_raw(topic, log_time_ns, &buf, None);
        }
        self.buf = buf;
    }

    /// The clients that subscribed to `/scene` since the last call.
    pub fn take_scene_subscribers(&self) -> Vec<SinkId> {
        std::mem::take(
            &mut *self
                .listener
                .scene_subscribers
                .lock()
                .unwrap_or_else(|p| p.into_inner()),
        )
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        for c in self.channels.values() {
            c.close();
        }
        if let Some(h) = self.handle.take() {
            // close the connections gracefully, but never wait long on a client that does not
            // read (its socket buffer is full): past the grace time it is left to the exit
            let shutdown = h.stop();
            let (tx, rx) = std::sync::mpsc::channel();
            let waiter = std::thread::spawn(move || {
                shutdown.wait_blocking();
                let _ = tx.send(());
            });
            match rx.recv_timeout(SHUTDOWN_GRACE) {
                Ok(()) => {
                    let _ = waiter.join();
                }
                Err(_) => eprintln!(
                    "acquire: live: a client did not close within {} s; dropping it",
                    SHUTDOWN_GRACE.as_secs()
                ),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_or_fail_in_one_line() {
        assert_eq!(parse_addr("127.0.0.1:8765").unwrap(), ("127.0.0.1".to_string(), 8765));
        assert_eq!(parse_addr("[::1]:0").unwrap(), ("[::1]".to_string(), 0));
        for bad in ["8765", "127.0.0.1:", "127.0.0.1:99999", ":8765"] {
            let e = parse_addr(bad).unwrap_err().to_string();
            assert!(e.starts_with("--live ") && !e.contains('\n'), "{e}");
        }
        for t in topics::TOPICS.iter() {
            if let Encoding::Protobuf(name) = t.encoding {
                assert!(proto_schema(name).is_some(), "{name}");
            }
        }
    }
}
