//! The tokio server: the `tandem-api` thread, binding the socket, accepting connections (peer
//! credentials against `[api]`, the client limit), each connection's bounded queue, and carrying
//! out what [`super::handle_request`] decided. It meets the control thread only through the
//! triple buffer of snapshots and the bounded command ring; nothing here waits on it.

use std::cell::{Cell, RefCell};
use std::io;
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Duration;

use serde_json::Value;
use tokio::io::AsyncWriteExt;
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::mpsc;

use tandem_proto::request::Tune;
use tandem_proto::{COMMANDS, MAX_LINE_BYTES, MAX_TELEMETRY_HZ, code, error_reply, ok_reply};

use super::request::{Action, ApiLimits, CalRequest, ConfigView, RequestContext, handle_request};
use super::stream::{IdentityLog, LineReader, ReadLine, identity_task, log_identities, sampler, watchdog_task};
use super::{SOCKET_MODE, WRITE_TIMEOUT};
use crate::calibration::service::Service as CalibrationService;
use crate::config::service::{Access, ApiConfig};
use crate::telemetry::{Command, StatusSnapshot};

/// Back-off after a failed `accept` (for example EMFILE), so the loop does not spin.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("cannot create socket directory {path}: {source}")]
    CreateDir { path: PathBuf, source: io::Error },
    #[error("another tandemd is already listening on {path}")]
    AlreadyListening { path: PathBuf },
    #[error("{path} exists and is not a socket; refusing to replace it")]
    NotASocket { path: PathBuf },
    #[error("cannot check existing socket {path}: {source}")]
    Probe { path: PathBuf, source: io::Error },
    #[error("cannot remove stale socket {path}: {source}")]
    RemoveStale { path: PathBuf, source: io::Error },
    #[error("cannot bind {path}: {source}")]
    Bind { path: PathBuf, source: io::Error },
    #[error("cannot set mode of {path}: {source}")]
    SetMode { path: PathBuf, source: io::Error },
    #[error("cannot give {path} to group {gid} (api.socket_group): {source}")]
    SetGroup { path: PathBuf, gid: u32, source: nix::Error },
    #[error("cannot use the socket passed by the service manager: {0}")]
    Inherited(io::Error),
    #[error("cannot start the API thread: {0}")]
    Thread(io::Error),
}

/// Where the server listens.
#[derive(Debug)]
pub enum Listen {
    /// Bind this path (creating its directory, replacing a stale socket).
    Path(PathBuf),
    /// A listener the service manager passed (socket activation); its file is not ours.
    Inherited(std::os::unix::net::UnixListener),
}

/// One axis as the server meets it: its name, the snapshots its control thread publishes, the
/// ring its commands go into, its limits and config, and its calibration service.
#[derive(Debug)]
pub struct AxisLink {
    pub name: String,
    pub status: triple_buffer::Output<StatusSnapshot>,
    pub commands: rtrb::Producer<Command>,
    pub limits: ApiLimits,
    pub config: ConfigView,
    /// Its calibration job (None: the `calibrat*` commands answer `bad_state` for it).
    pub calibration: Option<std::sync::Arc<CalibrationService>>,
}

/// Everything the server is configured with.
#[derive(Debug, Clone)]
pub struct ServerSettings {
    /// The sole axis's limits, config and calibration, for [`spawn`] ([`spawn_axes`] takes
    /// each axis's from its [`AxisLink`]).
    pub limits: ApiLimits,
    pub api: ApiConfig,
    /// The daemon's uid: always allowed to command.
    pub own_uid: u32,
    /// Control period, for the highest `subscribe` rate.
    pub period_ns: u64,
    pub config: ConfigView,
    /// Send `WATCHDOG=1` this often, and only while the status cycle counter advances.
    pub watchdog_interval: Option<Duration>,
    /// The daemon's calibration job (None: the `calibrat*` commands answer `bad_state`).
    pub calibration: Option<std::sync::Arc<CalibrationService>>,
    /// The recording's request log (`/api/requests`): every request that commands the axis or
    /// is refused, with the client's credentials (None: not recording).
    pub api_log: Option<crate::recording::ApiLog>,
}

impl ServerSettings {
    /// Defaults for tests and tools: default `[api]`, a 1 ms period, no config, no watchdog.
    pub fn new(limits: ApiLimits) -> Self {
        Self {
            limits,
            api: ApiConfig::default(),
            own_uid: nix::unistd::geteuid().as_raw(),
            period_ns: 1_000_000,
            config: ConfigView::default(),
            watchdog_interval: None,
            calibration: None,
            api_log: None,
        }
    }

    fn max_rate_hz(&self) -> f64 {
        let cycle_hz = 1e9 / self.period_ns.max(1) as f64;
        cycle_hz.min(MAX_TELEMETRY_HZ)
    }
}

/// The running socket server. Dropping it shuts it down, as [`ApiServer::shutdown`] does.
#[derive(Debug)]
pub struct ApiServer {
    socket_path: Option<PathBuf>,
    /// (device, inode) of the socket we bound, so shutdown removes only our own file.
    socket_id: Option<(u64, u64)>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// One connection's subscription.
pub(super) struct Subscriber {
    pub(super) conn: u64,
    /// The axis it streams (`None`: every axis).
    pub(super) axis: Option<usize>,
    /// The subscribe request's `id`, already serialised.
    pub(super) id_json: String,
    pub(super) period_ns: Option<u64>,
    pub(super) next_due_ns: u64,
    pub(super) events: bool,
    pub(super) out: mpsc::Sender<String>,
    pub(super) dropped: u64,
}

/// What the connections share. Only ever borrowed inside synchronous code, never across an
/// `.await`, so the `RefCell` cannot be borrowed twice.
pub(super) struct Shared {
    /// Every axis, in config order; at least one.
    pub(super) axes: Vec<AxisLink>,
    pub(super) settings: ServerSettings,
    pub(super) subscribers: Vec<Subscriber>,
    pub(super) active: usize,
    pub(super) next_conn: u64,
    /// The identities logged so far, per axis.
    pub(super) identity_logs: Vec<IdentityLog>,
}

impl Shared {
    /// Whether the daemon runs several axes (then statuses and stream messages carry names).
    pub(super) fn several(&self) -> bool {
        self.axes.len() > 1
    }
}

/// Starts the API server for one axis (see [`spawn_axes`]); its limits, config and
/// calibration are the settings'.
pub fn spawn(
    listen: Listen,
    status: triple_buffer::Output<StatusSnapshot>,
    commands: rtrb::Producer<Command>,
    settings: ServerSettings,
) -> Result<ApiServer, ServerError> {
    let axis = AxisLink {
        name: String::new(),
        status,
        commands,
        limits: settings.limits,
        config: settings.config.clone(),
        calibration: settings.calibration.clone(),
    };
    spawn_axes(listen, vec![axis], settings)
}

/// Starts the API server for every axis of `axes` (at least one; a request names its axis
/// with `"axis"`).
///
/// With [`Listen::Path`] it creates the parent directory, replaces a stale socket file (one
/// nobody answers on), binds, sets the file mode to 0660 and the group from `[api]`. Then it
/// starts the `tandem-api` thread.
pub fn spawn_axes(listen: Listen, axes: Vec<AxisLink>, settings: ServerSettings) -> Result<ApiServer, ServerError> {
    let runtime =
        tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build().map_err(ServerError::Thread)?;
    let (listener, socket_path, socket_id) = match listen {
        Listen::Inherited(std_listener) => {
            std_listener.set_nonblocking(true).map_err(ServerError::Inherited)?;
            let _entered = runtime.enter();
            let l = UnixListener::from_std(std_listener).map_err(ServerError::Inherited)?;
            (l, None, None)
        }
        Listen::Path(path) => {
            let (l, id) = bind(&runtime, &path, settings.api.socket_group)?;
            (l, Some(path), id)
        }
    };
    let remove_ours = |p: &Option<PathBuf>| {
        if let Some(p) = p {
            let _ = std::fs::remove_file(p);
        }
    };

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel();
    let identity_logs = axes.iter().map(|_| IdentityLog::default()).collect();
    let shared = Shared { axes, settings, subscribers: Vec::new(), active: 0, next_conn: 0, identity_logs };
    let thread = std::thread::Builder::new().name("tandem-api".into()).spawn(move || {
        let local = tokio::task::LocalSet::new();
        local.block_on(&runtime, serve(listener, shared, stop_rx));
        // Dropping the LocalSet here drops every connection task, closing their sockets.
    });
    let thread = match thread {
        Ok(t) => t,
        Err(e) => {
            remove_ours(&socket_path);
            return Err(ServerError::Thread(e));
        }
    };
    match &socket_path {
        Some(p) => tracing::info!(socket = %p.display(), "API listening"),
        None => tracing::info!("API listening on the socket passed by the service manager"),
    }
    Ok(ApiServer { socket_path, socket_id, stop: Some(stop_tx), thread: Some(thread) })
}

type Bound = (UnixListener, Option<(u64, u64)>);

fn bind(runtime: &tokio::runtime::Runtime, path: &Path, group: Option<u32>) -> Result<Bound, ServerError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ServerError::CreateDir { path: dir.to_path_buf(), source })?;
    }
    remove_stale_socket(path)?;
    let listener = {
        // Registering the listener needs the runtime's reactor.
        let _entered = runtime.enter();
        UnixListener::bind(path).map_err(|source| ServerError::Bind { path: path.into(), source })?
    };
    // Owner and group only. Between bind and this call the file has the umask's mode; the
    // umask is process-wide, so it is not changed here to narrow that window. The peer
    // credential check guards that window too.
    if let Err(source) = std::fs::set_permissions(path, std::fs::Permissions::from_mode(SOCKET_MODE)) {
        let _ = std::fs::remove_file(path);
        return Err(ServerError::SetMode { path: path.into(), source });
    }
    if let Some(gid) = group
        && let Err(source) = nix::unistd::chown(path, None, Some(nix::unistd::Gid::from_raw(gid)))
    {
        let _ = std::fs::remove_file(path);
        return Err(ServerError::SetGroup { path: path.into(), gid, source });
    }
    let socket_id = std::fs::symlink_metadata(path).ok().map(|m| (m.dev(), m.ino()));
    Ok((listener, socket_id))
}

/// Removes `path` if it is a socket nobody answers on. A live daemon is an error, and so is any
/// file that is not a socket: we never delete something we did not make.
fn remove_stale_socket(path: &Path) -> Result<(), ServerError> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(ServerError::Probe { path: path.into(), source });
        }
    };
    if !meta.file_type().is_socket() {
        return Err(ServerError::NotASocket { path: path.into() });
    }
    match std::os::unix::net::UnixStream::connect(path) {
        Ok(_) => Err(ServerError::AlreadyListening { path: path.into() }),
        Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
            tracing::info!(socket = %path.display(), "removing stale socket");
            std::fs::remove_file(path).map_err(|source| ServerError::RemoveStale { path: path.into(), source })
        }
        Err(source) => Err(ServerError::Probe { path: path.into(), source }),
    }
}

impl ApiServer {
    /// The socket file this server bound; `None` for a socket passed by the service manager.
    pub fn socket_path(&self) -> Option<&Path> {
        self.socket_path.as_deref()
    }

    /// Stops accepting, closes every connection, joins the thread and removes the socket file.
    pub fn shutdown(mut self) {
        self.stop_now();
    }

    fn stop_now(&mut self) {
        if let Some(stop) = self.stop.take() {
            // Err means the thread already ended; joining below reports why.
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the API thread panicked");
        }
        if let (Some(id), Some(path)) = (self.socket_id.take(), &self.socket_path) {
            let ours = std::fs::symlink_metadata(path).map(|m| (m.dev(), m.ino()) == id).unwrap_or(false);
            if ours && let Err(e) = std::fs::remove_file(path) {
                tracing::warn!(socket = %path.display(), "cannot remove socket: {e}");
            }
        }
    }
}

impl Drop for ApiServer {
    fn drop(&mut self) {
        self.stop_now();
    }
}

/// Frees the client slot and the subscription when a connection task ends, however it ends.
struct ClientSlot {
    shared: Rc<RefCell<Shared>>,
    conn: u64,
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        // Connection tasks never hold a borrow across an await, so this cannot collide.
        if let Ok(mut s) = self.shared.try_borrow_mut() {
            s.active = s.active.saturating_sub(1);
            let conn = self.conn;
            s.subscribers.retain(|sub| sub.conn != conn);
        }
    }
}

/// The peer's groups: the primary one from SO_PEERCRED, then the supplementary ones from
/// `/proc/<pid>/status` when that can be read.
fn peer_groups(gid: u32, pid: Option<i32>) -> Vec<u32> {
    let mut gids = vec![gid];
    if let Some(pid) = pid
        && let Ok(text) = std::fs::read_to_string(format!("/proc/{pid}/status"))
        && let Some(line) = text.lines().find_map(|l| l.strip_prefix("Groups:"))
    {
        gids.extend(line.split_whitespace().filter_map(|g| g.parse::<u32>().ok()));
    }
    gids
}

async fn serve(listener: UnixListener, shared: Shared, mut stop: tokio::sync::oneshot::Receiver<()>) {
    let watchdog = shared.settings.watchdog_interval;
    let shared = Rc::new(RefCell::new(shared));
    let wake_sampler = Rc::new(tokio::sync::Notify::new());
    tokio::task::spawn_local(sampler(Rc::clone(&shared), Rc::clone(&wake_sampler)));
    if let Some(interval) = watchdog {
        tokio::task::spawn_local(watchdog_task(Rc::clone(&shared), interval));
    }
    tokio::task::spawn_local(identity_task(Rc::clone(&shared)));
    let refused_logged = Cell::new(0u64);
    loop {
        tokio::select! {
            // Fires on shutdown, and also if the ApiServer vanished without sending.
            _ = &mut stop => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    let (api, own_uid, max_clients, active) = {
                        let s = shared.borrow();
                        (s.settings.api.clone(), s.settings.own_uid, s.settings.api.max_clients, s.active)
                    };
                    if active >= max_clients {
                        tracing::warn!("refusing client: {max_clients} already connected");
                        let msg = format!("too many clients ({max_clients} connected); try again later");
                        tokio::task::spawn_local(refuse(stream, code::BUSY, msg));
                        continue;
                    }
                    let peer = stream.peer_cred().ok().map(|c| Peer { uid: c.uid(), gid: c.gid(), pid: c.pid() });
                    let access = match stream.peer_cred() {
                        Ok(cred) => {
                            let gids = if api.uses_groups() { peer_groups(cred.gid(), cred.pid()) } else { vec![cred.gid()] };
                            match api.access(cred.uid(), &gids, own_uid) {
                                Some(a) => Ok(a),
                                None => Err(format!("uid {} (gid {}) is not allowed to use this socket", cred.uid(), cred.gid())),
                            }
                        }
                        Err(e) => Err(format!("cannot read the peer's credentials: {e}")),
                    };
                    let access = match access {
                        Ok(a) => a,
                        Err(msg) => {
                            // A flood of refused connections must not flood the journal.
                            let n = refused_logged.get() + 1;
                            refused_logged.set(n);
                            if n <= 10 || n.is_power_of_two() {
                                tracing::warn!("refusing client ({n} refused so far): {msg}");
                            }
                            tokio::task::spawn_local(refuse(stream, code::FORBIDDEN, msg));
                            continue;
                        }
                    };
                    let conn = {
                        let mut s = shared.borrow_mut();
                        s.active += 1;
                        s.next_conn += 1;
                        s.next_conn
                    };
                    let slot = ClientSlot { shared: Rc::clone(&shared), conn };
                    tokio::task::spawn_local(connection(stream, Rc::clone(&shared), slot, access, peer, Rc::clone(&wake_sampler)));
                }
                Err(e) => {
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            },
        }
    }
    // The daemon stops after the control thread ended: what its last status brought (a bring-up
    // that failed after reading some devices) is logged before the thread goes.
    log_identities(&shared);
    tracing::debug!("API stopped accepting");
}

async fn refuse(mut stream: UnixStream, code: &'static str, message: String) {
    let line = format!("{}\n", error_reply(&Value::Null, code, &message));
    let _ = tokio::time::timeout(WRITE_TIMEOUT, stream.write_all(line.as_bytes())).await;
    let _ = stream.shutdown().await;
}

/// Writes queued lines to the client; ends (closing the connection) when the client does not
/// take a line within [`WRITE_TIMEOUT`] or the socket fails.
async fn writer(mut half: tokio::net::unix::OwnedWriteHalf, mut lines: mpsc::Receiver<String>) {
    while let Some(line) = lines.recv().await {
        match tokio::time::timeout(WRITE_TIMEOUT, half.write_all(line.as_bytes())).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::debug!("client write failed: {e}");
                return;
            }
            Err(_) => {
                tracing::warn!("client did not read within {} s; closing", WRITE_TIMEOUT.as_secs());
                return;
            }
        }
    }
}

async fn connection(
    stream: UnixStream,
    shared: Rc<RefCell<Shared>>,
    slot: ClientSlot,
    access: Access,
    peer: Option<Peer>,
    wake_sampler: Rc<tokio::sync::Notify>,
) {
    let (read_half, write_half) = stream.into_split();
    let queue = shared.borrow().settings.api.subscriber_queue;
    let (out, out_rx) = mpsc::channel::<String>(queue);
    let mut writer_task = tokio::task::spawn_local(writer(write_half, out_rx));
    let mut lines = LineReader::new(tokio::io::BufReader::new(read_half), MAX_LINE_BYTES);
    let mut writer_done = false;
    loop {
        let read = tokio::select! {
            r = lines.next_line() => r,
            _ = &mut writer_task => {
                writer_done = true;
                break;
            }
        };
        let reply = match read {
            Ok(ReadLine::Eof) => break,
            Err(e) => {
                tracing::debug!("client read failed: {e}");
                break;
            }
            Ok(ReadLine::TooLarge) => error_reply(
                &Value::Null,
                code::TOO_LARGE,
                &format!("request line longer than {MAX_LINE_BYTES} bytes; discarded"),
            ),
            Ok(ReadLine::Line(bytes)) => match std::str::from_utf8(&bytes) {
                Err(_) => error_reply(&Value::Null, code::BAD_JSON, "request is not valid UTF-8"),
                // A blank line is not a request: no reply, so `socat` users can press Enter.
                Ok(s) if s.trim().is_empty() => continue,
                Ok(s) => {
                    let reply = answer(s, &shared, slot.conn, access, &out, &wake_sampler);
                    log_request(&shared.borrow(), slot.conn, peer, s, &reply);
                    reply
                }
            },
        };
        // Replies are never dropped: this waits for room in this client's own queue.
        if out.send(format!("{reply}\n")).await.is_err() {
            break;
        }
    }
    // The subscription holds a sender too: remove it, or the writer would wait forever.
    shared.borrow_mut().subscribers.retain(|sub| sub.conn != slot.conn);
    drop(out);
    if !writer_done {
        // Let queued replies go out (bounded by the writer's own timeout), then close.
        let _ = writer_task.await;
    }
    drop(slot);
}

/// The client at the other end of a connection (SO_PEERCRED).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Peer {
    uid: u32,
    gid: u32,
    pid: Option<i32>,
}

/// Logs a request to the recording when it commands the axis or was refused; status queries
/// (the bulk of the traffic) are not logged.
fn log_request(shared: &Shared, conn: u64, peer: Option<Peer>, line: &str, reply: &Value) {
    let Some(log) = shared.settings.api_log.as_ref() else { return };
    let ok = reply.get("ok") == Some(&Value::Bool(true));
    if ok {
        let cmd = serde_json::from_str::<Value>(line)
            .ok()
            .and_then(|v| v.get("cmd").and_then(Value::as_str).map(str::to_owned));
        let commands = cmd.is_some_and(|c| COMMANDS.iter().any(|(name, needs)| *needs && *name == c));
        if !commands {
            return;
        }
    }
    let mut request = line.trim_end().to_owned();
    if request.len() > crate::recording::ApiRecord::MAX_REQUEST_BYTES {
        let mut cut = crate::recording::ApiRecord::MAX_REQUEST_BYTES;
        while !request.is_char_boundary(cut) {
            cut -= 1;
        }
        request.truncate(cut);
    }
    let error = reply.get("error");
    let text = |k: &str| error.and_then(|e| e.get(k)).and_then(Value::as_str).map(str::to_owned);
    log.push(crate::recording::ApiRecord {
        t_ns: tandem_drivers::clock::monotonic_now_ns(),
        conn,
        uid: peer.map_or(u32::MAX, |p| p.uid),
        gid: peer.map_or(u32::MAX, |p| p.gid),
        pid: peer.and_then(|p| p.pid),
        request,
        reply: if ok { "ok".to_owned() } else { text("code").unwrap_or_else(|| "error".to_owned()) },
        message: text("message"),
    });
}

/// Answers one request: finds the axis it is for, reads that axis's latest snapshot, parses,
/// and carries out the action. With several axes, a request names its axis (`"axis"`); one
/// that names none is for every axis where that means something (`status`, `stop`,
/// `quick_stop`, `subscribe`, `unsubscribe`, `version`, `move_together`) and refused otherwise.
fn answer(
    line: &str,
    shared: &RefCell<Shared>,
    conn: u64,
    access: Access,
    out: &mpsc::Sender<String>,
    wake_sampler: &tokio::sync::Notify,
) -> Value {
    let mut guard = shared.borrow_mut();
    let s = &mut *guard;
    // The axis first: the rest of the request is answered as that axis's.
    let raw = match tandem_proto::request::RawRequest::split(line) {
        Ok(raw) => raw,
        // Not a request at all: answered (refused) as before, on any axis.
        Err(_) => return answer_axis(line, s, 0, conn, access, out, wake_sampler),
    };
    let id = raw.id.clone();
    let axis = match &raw.axis {
        Some(name) => match s.axes.iter().position(|a| a.name == *name) {
            Some(i) => Some(i),
            // The sole axis of a one-axis daemon answers to its config's name too.
            None if !s.several()
                && s.axes[0].config.json.pointer("/axis/name") == Some(&Value::from(name.as_str())) =>
            {
                Some(0)
            }
            None => {
                let names: Vec<&str> = s.axes.iter().map(|a| a.name.as_str()).collect();
                return error_reply(
                    &id,
                    code::BAD_REQUEST,
                    &format!("no axis named {name:?}; this daemon runs {}", names.join(", ")),
                );
            }
        },
        None if !s.several() => Some(0),
        None => None,
    };
    if raw.cmd == "move_together" {
        if raw.needs_command && access != Access::Command {
            return error_reply(
                &id,
                code::FORBIDDEN,
                "this connection is read-only; `move_together` needs command access",
            );
        }
        return match raw.parse() {
            Ok(tandem_proto::Request::MoveTogether { targets, unit }) => move_together(s, &id, &targets, unit),
            Ok(_) => error_reply(&id, code::BAD_REQUEST, "move_together: unexpected request"),
            Err(r) => error_reply(&id, r.code, &r.message),
        };
    }
    let line = strip_axis(line, raw.axis.is_some());
    match axis {
        Some(i) => answer_axis(&line, s, i, conn, access, out, wake_sampler),
        None => match raw.cmd {
            "status" => every_status(s, &line, access),
            // The robot's stop: every axis (a refusal on one is the reply).
            "stop" | "quick_stop" => {
                let mut reply = Value::Null;
                for i in 0..s.axes.len() {
                    let r = answer_axis(&line, s, i, conn, access, out, wake_sampler);
                    if reply.is_null() || r.get("ok") != Some(&Value::Bool(true)) {
                        reply = r;
                    }
                }
                reply
            }
            "subscribe" | "unsubscribe" | "version" => {
                let reply = answer_axis(&line, s, 0, conn, access, out, wake_sampler);
                // A subscription naming no axis streams every axis.
                if let Some(sub) = s.subscribers.iter_mut().find(|x| x.conn == conn) {
                    sub.axis = None;
                }
                reply
            }
            cmd => {
                let names: Vec<&str> = s.axes.iter().map(|a| a.name.as_str()).collect();
                error_reply(
                    &id,
                    code::BAD_REQUEST,
                    &format!(
                        "this daemon runs {} axes ({}): `{cmd}` must name one with \"axis\" (tandemctl --axis NAME)",
                        names.len(),
                        names.join(", ")
                    ),
                )
            }
        },
    }
}

/// The request line without its `axis` field (the per-axis parser refuses unknown fields).
fn strip_axis(line: &str, has_axis: bool) -> String {
    if !has_axis {
        return line.to_owned();
    }
    match serde_json::from_str::<Value>(line) {
        Ok(Value::Object(mut m)) => {
            m.remove("axis");
            Value::Object(m).to_string()
        }
        _ => line.to_owned(),
    }
}

/// `status` naming no axis on a daemon with several: the first axis's as `status`, and every
/// axis's in `axes`.
fn every_status(s: &mut Shared, line: &str, access: Access) -> Value {
    let mut statuses = Vec::with_capacity(s.axes.len());
    for a in &mut s.axes {
        let mut st = super::views::status(a.status.read());
        st.axis = Some(a.name.clone());
        statuses.push(st);
    }
    let raw = tandem_proto::request::RawRequest::split(line);
    let id = raw.as_ref().map_or(Value::Null, |r| r.id.clone());
    let _ = access;
    let first = statuses.first().cloned();
    match first {
        Some(status) => ok_reply(&id, &tandem_proto::reply::StatusReply { status, axes: Some(statuses) }),
        None => error_reply(&id, code::BAD_STATE, "no axes"),
    }
}

/// A coordinated move ([`super::together::plan`]): nothing is queued unless every axis takes
/// its share.
fn move_together(
    s: &mut Shared,
    id: &Value,
    targets: &std::collections::BTreeMap<String, f64>,
    unit: tandem_proto::Unit,
) -> Value {
    let snapshots: Vec<StatusSnapshot> = s.axes.iter_mut().map(|a| *a.status.read()).collect();
    let axes: Vec<super::together::AxisNow<'_>> = s
        .axes
        .iter()
        .zip(&snapshots)
        .map(|(a, status)| super::together::AxisNow {
            name: &a.name,
            status,
            limits: &a.limits,
            config: &a.config,
            calibrating: a.calibration.as_deref().is_some_and(CalibrationService::moving),
            room: a.commands.slots() > 0,
        })
        .collect();
    let (reply, shares) = match super::together::plan(targets, unit, &axes, s.settings.period_ns) {
        Ok(x) => x,
        Err(r) => return error_reply(id, r.code, &r.message),
    };
    for (i, command) in shares {
        // Room was checked in the plan, and this thread is the rings' only producer.
        let _ = s.axes[i].commands.push(command);
    }
    ok_reply(id, &reply)
}

/// Answers a request for axis `i`.
fn answer_axis(
    line: &str,
    s: &mut Shared,
    i: usize,
    conn: u64,
    access: Access,
    out: &mpsc::Sender<String>,
    wake_sampler: &tokio::sync::Notify,
) -> Value {
    let several = s.several();
    let max_rate_hz = s.settings.max_rate_hz();
    let a = &mut s.axes[i];
    let status = *a.status.read();
    let ctx = RequestContext {
        status: &status,
        limits: &a.limits,
        access,
        max_rate_hz,
        config: &a.config,
        axis_name: several.then_some(a.name.as_str()),
    };
    let (reply, action) = handle_request(line, &ctx);
    let cal = a.calibration.as_deref();
    match action {
        Action::None => reply,
        // Identification runs its experiments on the control thread as one long step of its
        // axis (calibration::identify), which a bus thread running several axes as one cycle
        // cannot give it yet: the other axes would go without SYNC, RPDOs and heartbeat.
        Action::Calibration(CalRequest::Start(spec)) if several && spec.tune != Tune::No => {
            let id = reply.get("id").cloned().unwrap_or(Value::Null);
            error_reply(
                &id,
                code::BAD_STATE,
                "tuning (identification) runs only on a daemon with one axis so far; calibrate this axis with \
                 \"tune\": \"no\" (tandemctl calibrate --no-tune), or tune it offline with tandem-calibrate tune",
            )
        }
        Action::Calibration(req) => {
            let id = reply.get("id").cloned().unwrap_or(Value::Null);
            calibration_reply(cal, req, &status, &id)
        }
        Action::Command(command)
            if cal.is_some_and(CalibrationService::moving) && !allowed_while_calibrating(&command) =>
        {
            let id = reply.get("id").cloned().unwrap_or(Value::Null);
            error_reply(
                &id,
                code::BAD_STATE,
                "a calibration job is moving the axis; calibration_cancel (or stop) ends it first",
            )
        }
        Action::Command(command) => {
            if let Some(c) = cal
                && allowed_while_calibrating(&command)
            {
                c.cancel_quietly();
            }
            match a.commands.push(command) {
                Ok(()) => reply,
                Err(rtrb::PushError::Full(_)) => {
                    let id = reply.get("id").cloned().unwrap_or(Value::Null);
                    error_reply(
                        &id,
                        code::BUSY,
                        "command queue is full; the control thread has not caught up, try again",
                    )
                }
            }
        }
        Action::Subscribe(sub) => {
            s.subscribers.retain(|x| x.conn != conn);
            let period_ns = (sub.rate_hz > 0.0).then(|| (1e9 / sub.rate_hz) as u64);
            s.subscribers.push(Subscriber {
                conn,
                axis: Some(i),
                id_json: sub.id.to_string(),
                period_ns,
                next_due_ns: 0,
                events: sub.events,
                out: out.clone(),
                dropped: 0,
            });
            wake_sampler.notify_one();
            reply
        }
        Action::Unsubscribe => {
            s.subscribers.retain(|x| x.conn != conn);
            reply
        }
    }
}

/// Stop, quick stop and disable also end a calibration job; everything else that moves the
/// axis waits until it is over.
fn allowed_while_calibrating(command: &Command) -> bool {
    matches!(command, Command::Stop | Command::QuickStop | Command::Disable)
}

/// Answers a calibration request through the service.
fn calibration_reply(cal: Option<&CalibrationService>, req: CalRequest, status: &StatusSnapshot, id: &Value) -> Value {
    let Some(cal) = cal else {
        return error_reply(id, code::BAD_STATE, "this server has no calibration service");
    };
    let r = match req {
        CalRequest::Start(spec) => cal.start(spec, status),
        CalRequest::Status => Ok(cal.status()),
        CalRequest::Cancel => cal.cancel(),
        CalRequest::Load { file, model } => cal.load(&file, model.as_deref()),
    };
    match r {
        Ok(fields) => ok_reply(id, &fields),
        Err(e) => error_reply(id, e.code, &e.message),
    }
}

#[cfg(test)]
#[path = "server_tests.rs"]
mod tests;
