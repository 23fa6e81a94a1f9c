//! The client socket API: a Unix-socket server speaking newline-delimited JSON (the protocol
//! itself, its types and the blocking client are in the `tandem-proto` crate).
//!
//! The server runs a tokio current-thread runtime on its own thread (`tandem-api`). It meets the
//! control thread only through two lock-free structures it is handed at start-up: the triple
//! buffer the control thread publishes [`StatusSnapshot`](crate::telemetry::StatusSnapshot)s
//! into (the API only reads the latest one), and the bounded `rtrb` ring it pushes
//! [`Command`](crate::telemetry::Command)s into. When that ring is full the request is refused
//! with `busy`; nothing here ever waits on the control thread.
//!
//! Each connection has a bounded outgoing queue. Replies wait for room in it (only that client
//! is slowed); telemetry and events are dropped when it is full, counted, and the count travels
//! in every later stream message to that client. A client that does not take a line within 5 s
//! is disconnected.
//!
//! Who may connect is decided per connection from its peer credentials (SO_PEERCRED) against
//! `[api]` (see [`crate::config::service`]): command access, read-only access, or a `forbidden`
//! line and the connection closed.
//!
//! - [`request`]: one line in, a refusal or a reply and an [`Action`] out (pure);
//! - [`views`]: the snapshot and the config as the protocol's types (pure);
//! - [`together`]: `move_together` planned: each axis's share of a coordinated move (pure);
//! - `server`: the thread, the socket, the connections and their queues;
//! - `stream`: the subscribers' sampler, the watchdog gate, the identity log, the bounded line
//!   reader.
//!
//! Must not be used by the control cycle or the calibration service (they do not depend on the
//! API; the service takes `tandem_proto` requests).
//!
//! ```text
//! -> {"id":7,"cmd":"move","position":30.0,"unit":"deg"}
//! <- {"ok":true,"id":7,"target_rad":0.5235987755982988,...}
//! -> {"cmd":"frobnicate"}
//! <- {"ok":false,"id":null,"error":{"code":"unknown_cmd","message":"..."}}
//! ```

use std::time::Duration;

pub mod request;
mod server;
mod stream;
pub mod together;
pub mod views;

pub use request::{Action, ApiLimits, CalRequest, ConfigView, RequestContext, Subscription, handle_request};
pub use server::{ApiServer, AxisLink, Listen, ServerError, ServerSettings, spawn, spawn_axes};
pub use stream::{IdentityLog, WatchdogGate};
pub use views::{config_json, events_between, status_json};

/// Most clients connected at once by default (`[api] max_clients`); further connections get
/// one `busy` line and are closed.
pub const MAX_CLIENTS: usize = crate::config::service::DEFAULT_MAX_CLIENTS;
/// Mode of the socket file: owner and group may connect, nobody else.
pub const SOCKET_MODE: u32 = 0o660;
/// A client that does not take its reply within this long is dropped, so it cannot hold a slot.
const WRITE_TIMEOUT: Duration = Duration::from_secs(5);
