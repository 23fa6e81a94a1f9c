//! The client socket API: a Unix-socket server speaking newline-delimited JSON, and the
//! blocking client that `tandemctl` and the integration tests use.
//!
//! The server runs a tokio current-thread runtime on its own thread (`tandem-api`). It meets the
//! control thread only through two lock-free structures it is handed at start-up: the triple
//! buffer the control thread publishes [`StatusSnapshot`]s into (the API only reads the latest
//! one), and the bounded `rtrb` ring it pushes [`Command`]s into. When that ring is full the
//! request is refused with `busy`; nothing here ever waits on the control thread.
//!
//! Request parsing is the pure function [`handle_request`], so the protocol is tested without
//! sockets. The wire format is described in `docs/api.md`:
//!
//! ```text
//! -> {"id":7,"cmd":"move","position":30.0,"unit":"deg"}
//! <- {"ok":true,"id":7,"target_rad":0.5235987755982988}
//! -> {"cmd":"frobnicate"}
//! <- {"ok":false,"id":null,"error":{"code":"unknown_cmd","message":"..."}}
//! ```

use std::cell::{Cell, RefCell};
use std::io::{self, BufRead, BufReader, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Duration;

use serde_json::{Map, Value, json};
use tokio::io::{AsyncBufRead, AsyncBufReadExt, AsyncWriteExt};
use tokio::net::{UnixListener, UnixStream};

use crate::telemetry::{AxisState, Command, FaultCode, MAX_DRIVES, StatusSnapshot};

/// Socket path of the embedded default config, and `tandemctl`'s default.
pub const DEFAULT_SOCKET_PATH: &str = "/tmp/tandem/tandemd.sock";
/// Wire protocol version, reported by `version`. Bump it when a reply field changes meaning or
/// disappears; adding fields or commands does not bump it.
pub const PROTOCOL_VERSION: u32 = 1;
/// Longest request line accepted, newline excluded.
pub const MAX_LINE_BYTES: usize = 64 * 1024;
/// Most clients connected at once; further connections get one `busy` line and are closed.
pub const MAX_CLIENTS: usize = 32;
/// Mode of the socket file: owner and group may command the axis, nobody else.
pub const SOCKET_MODE: u32 = 0o660;
/// Output-encoder resolution used when `tandemctl` reports errors in counts.
pub const OUTPUT_COUNTS_PER_REV: f64 = 131_072.0; // 2^17

/// A client that does not take its reply within this long is dropped, so it cannot hold a slot.
const WRITE_TIMEOUT: Duration = Duration::from_secs(5);
/// Back-off after a failed `accept` (for example EMFILE), so the loop does not spin.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);
/// Default read timeout of [`Client`].
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(2);

/// Position limits the API enforces on `move`, output-referred, inclusive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApiLimits {
    pub position_min_rad: f64,
    pub position_max_rad: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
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
    #[error("cannot start the API thread: {0}")]
    Thread(io::Error),
    #[error("cannot connect to {path}: {source}")]
    Connect { path: PathBuf, source: io::Error },
    #[error("i/o error talking to the daemon: {0}")]
    Io(io::Error),
    #[error("timed out waiting for a reply from the daemon")]
    Timeout,
    #[error("the daemon closed the connection")]
    Closed,
    #[error("the daemon sent an invalid reply: {0}")]
    BadReply(String),
    #[error("{code}: {message}")]
    Refused { code: String, message: String },
}

// ---------------------------------------------------------------------------------------------
// Protocol (pure)
// ---------------------------------------------------------------------------------------------

/// Error codes, a stable contract (see `docs/api.md`).
mod code {
    pub const BAD_JSON: &str = "bad_json";
    pub const BAD_REQUEST: &str = "bad_request";
    pub const UNKNOWN_CMD: &str = "unknown_cmd";
    pub const OUT_OF_RANGE: &str = "out_of_range";
    pub const NOT_ENABLED: &str = "not_enabled";
    pub const BUSY: &str = "busy";
    pub const TOO_LARGE: &str = "too_large";
}

/// `{"ok":false,"id":..,"error":{"code":..,"message":..}}`. The message is kept to one line.
pub fn error_reply(id: &Value, code: &str, message: &str) -> Value {
    let message: String = message.chars().map(|c| if c == '\n' || c == '\r' { ' ' } else { c }).collect();
    json!({"ok": false, "id": id, "error": {"code": code, "message": message}})
}

fn ok_reply(id: &Value, fields: Map<String, Value>) -> Value {
    let mut reply = Map::new();
    reply.insert("ok".into(), Value::Bool(true));
    reply.insert("id".into(), id.clone());
    reply.extend(fields);
    Value::Object(reply)
}

/// The `status` object. Its field names are a stable contract.
pub fn status_json(s: &StatusSnapshot) -> Value {
    let n = usize::from(s.n_drives).min(MAX_DRIVES);
    let drives: Vec<Value> = s.drives[..n]
        .iter()
        .map(|d| {
            json!({
                "node_id": d.node_id,
                "position_rad": d.position_rad,
                "torque_nm": d.torque_nm,
                "state": d.state.name(),
            })
        })
        .collect();
    let last_fault = match s.last_fault {
        None => Value::Null,
        Some((node_id, fault)) => {
            let mut f = json!({"node_id": node_id, "code": fault.name()});
            if let (FaultCode::DriveFault { emcy_code }, Value::Object(m)) = (fault, &mut f) {
                m.insert("emcy_code".into(), json!(emcy_code));
            }
            f
        }
    };
    // Non-finite floats become null (serde_json has no NaN); nothing here can fail.
    json!({
        "cycle": s.cycle,
        "t_ns": s.t_ns,
        "axis_state": s.axis_state.name(),
        "mode": s.mode.name(),
        "output_position_rad": s.output_position_rad,
        "target_position_rad": s.target_position_rad,
        "setpoint_rad": s.setpoint_rad,
        "delta_rad": s.delta_rad,
        "in_position": s.in_position,
        "last_fault": last_fault,
        "missed_frames_total": s.missed_frames_total,
        "recorder_dropped": s.recorder_dropped,
        "drives": drives,
    })
}

/// A refused request: error code and one-line message.
struct Refusal(&'static str, String);

fn bad_request(message: String) -> Refusal {
    Refusal(code::BAD_REQUEST, message)
}

/// Parses and answers one request line against the latest snapshot.
///
/// Returns the reply and, for an accepted `move`, the command to push to the control thread.
/// Never panics; every input gets a reply carrying `"ok"`. The caller turns a full command ring
/// into a `busy` reply.
pub fn handle_request(line: &str, status: &StatusSnapshot, limits: &ApiLimits) -> (Value, Option<Command>) {
    let request: Value = match serde_json::from_str(line) {
        Ok(v) => v,
        Err(e) => {
            let reply = error_reply(&Value::Null, code::BAD_JSON, &format!("request is not valid JSON: {e}"));
            return (reply, None);
        }
    };
    let Value::Object(obj) = request else {
        let reply = error_reply(&Value::Null, code::BAD_REQUEST, "request must be a JSON object");
        return (reply, None);
    };
    let id = obj.get("id").cloned().unwrap_or(Value::Null);
    match dispatch(&obj, status, limits) {
        Ok((fields, command)) => (ok_reply(&id, fields), command),
        Err(Refusal(code, message)) => (error_reply(&id, code, &message), None),
    }
}

type Accepted = (Map<String, Value>, Option<Command>);

fn dispatch(obj: &Map<String, Value>, status: &StatusSnapshot, limits: &ApiLimits) -> Result<Accepted, Refusal> {
    let cmd = match obj.get("cmd") {
        None => return Err(bad_request("missing field `cmd`".into())),
        Some(Value::String(s)) => s.as_str(),
        Some(_) => return Err(bad_request("field `cmd` must be a string".into())),
    };
    match cmd {
        "move" => {
            only_fields(obj, &["id", "cmd", "position", "unit"])?;
            handle_move(obj, status, limits)
        }
        "status" => {
            only_fields(obj, &["id", "cmd"])?;
            let mut fields = Map::new();
            fields.insert("status".into(), status_json(status));
            Ok((fields, None))
        }
        "version" => {
            only_fields(obj, &["id", "cmd"])?;
            let mut fields = Map::new();
            fields.insert("protocol".into(), json!(PROTOCOL_VERSION));
            fields.insert("version".into(), json!(env!("CARGO_PKG_VERSION")));
            Ok((fields, None))
        }
        other => Err(Refusal(
            code::UNKNOWN_CMD,
            format!("unknown cmd {}; expected move, status or version", Value::String(other.into())),
        )),
    }
}

/// Unknown fields are refused rather than ignored: a motion command with a misspelt or
/// not-yet-supported option must not run as if the option were absent.
fn only_fields(obj: &Map<String, Value>, allowed: &[&str]) -> Result<(), Refusal> {
    match obj.keys().find(|k| !allowed.contains(&k.as_str())) {
        None => Ok(()),
        Some(k) => Err(bad_request(format!("unknown field {}", Value::String(k.clone())))),
    }
}

fn handle_move(obj: &Map<String, Value>, status: &StatusSnapshot, limits: &ApiLimits) -> Result<Accepted, Refusal> {
    let position = match obj.get("position") {
        None => return Err(bad_request("missing field `position`".into())),
        Some(v) => v.as_f64().ok_or_else(|| bad_request("field `position` must be a number".into()))?,
    };
    let unit = match obj.get("unit") {
        None => {
            return Err(bad_request("missing field `unit` (\"deg\" or \"rad\")".into()));
        }
        Some(Value::String(s)) => s.as_str(),
        Some(_) => return Err(bad_request("field `unit` must be a string".into())),
    };
    let target_rad = match unit {
        "rad" => position,
        "deg" => position.to_radians(),
        _ => {
            return Err(bad_request("field `unit` must be \"deg\" or \"rad\"".into()));
        }
    };
    let (min, max) = (limits.position_min_rad, limits.position_max_rad);
    if !target_rad.is_finite() || target_rad < min || target_rad > max {
        return Err(Refusal(
            code::OUT_OF_RANGE,
            format!(
                "target {target_rad:.6} rad ({:.4} deg) is outside the limits \
                 [{min:.6}, {max:.6}] rad ([{:.4}, {:.4}] deg)",
                target_rad.to_degrees(),
                min.to_degrees(),
                max.to_degrees()
            ),
        ));
    }
    if status.axis_state != AxisState::Enabled {
        return Err(Refusal(
            code::NOT_ENABLED,
            format!("axis is {}, not enabled; moves are accepted only when enabled", status.axis_state.name()),
        ));
    }
    let mut fields = Map::new();
    fields.insert("target_rad".into(), json!(target_rad));
    Ok((fields, Some(Command::move_to(target_rad))))
}

/// Parses an angle with a unit into radians: `30deg`, `30 deg`, `30°`, `-5.5deg`, `0.52rad`.
pub fn parse_angle(s: &str) -> Result<f64, String> {
    let t = s.trim();
    let (number, to_rad): (&str, fn(f64) -> f64) = if let Some(n) = t.strip_suffix("deg") {
        (n, f64::to_radians)
    } else if let Some(n) = t.strip_suffix('°') {
        (n, f64::to_radians)
    } else if let Some(n) = t.strip_suffix("rad") {
        (n, |x| x)
    } else if t.parse::<f64>().is_ok() {
        return Err("give a unit: 30deg or 0.52rad".into());
    } else {
        return Err(format!("cannot read angle {t:?}: expected a number and a unit, like 30deg or 0.52rad"));
    };
    let number = number.trim_end();
    // f64::from_str also takes "inf" and "NaN"; an angle must be finite.
    match number.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(to_rad(v)),
        _ => Err(format!("cannot read angle {t:?}: expected a number and a unit, like 30deg or 0.52rad")),
    }
}

// ---------------------------------------------------------------------------------------------
// Server
// ---------------------------------------------------------------------------------------------

/// The running socket server. Dropping it shuts it down, as [`ApiServer::shutdown`] does.
#[derive(Debug)]
pub struct ApiServer {
    socket_path: PathBuf,
    /// (device, inode) of the socket we bound, so shutdown removes only our own file.
    socket_id: Option<(u64, u64)>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// What the connections share. Only ever borrowed inside synchronous code, never across an
/// `.await`, so the `RefCell` cannot be borrowed twice.
struct Shared {
    status: triple_buffer::Output<StatusSnapshot>,
    commands: rtrb::Producer<Command>,
    limits: ApiLimits,
}

/// Starts the API server on `socket_path`.
///
/// Creates the parent directory, replaces a stale socket file (one nobody answers on), binds,
/// sets the file mode to 0660 and starts the `tandem-api` thread.
pub fn spawn(
    socket_path: &Path,
    status: triple_buffer::Output<StatusSnapshot>,
    commands: rtrb::Producer<Command>,
    limits: ApiLimits,
) -> Result<ApiServer, ApiError> {
    let path = socket_path.to_path_buf();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ApiError::CreateDir { path: dir.to_path_buf(), source })?;
    }
    remove_stale_socket(&path)?;

    let runtime =
        tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build().map_err(ApiError::Thread)?;
    let listener = {
        // Registering the listener needs the runtime's reactor.
        let _entered = runtime.enter();
        UnixListener::bind(&path).map_err(|source| ApiError::Bind { path: path.clone(), source })?
    };
    // Owner and group only. Between bind and this call the file has the umask's mode; the
    // umask is process-wide, so it is not changed here to narrow that window.
    if let Err(source) = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(SOCKET_MODE)) {
        let _ = std::fs::remove_file(&path);
        return Err(ApiError::SetMode { path, source });
    }
    let socket_id = std::fs::symlink_metadata(&path).ok().map(|m| (m.dev(), m.ino()));

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel();
    let shared = Shared { status, commands, limits };
    let thread = std::thread::Builder::new().name("tandem-api".into()).spawn(move || {
        let local = tokio::task::LocalSet::new();
        local.block_on(&runtime, serve(listener, shared, stop_rx));
        // Dropping the LocalSet here drops every connection task, closing their sockets.
    });
    let thread = match thread {
        Ok(t) => t,
        Err(e) => {
            let _ = std::fs::remove_file(&path);
            return Err(ApiError::Thread(e));
        }
    };
    tracing::info!(socket = %path.display(), "API listening");
    Ok(ApiServer { socket_path: path, socket_id, stop: Some(stop_tx), thread: Some(thread) })
}

/// Removes `path` if it is a socket nobody answers on. A live daemon is an error, and so is any
/// file that is not a socket: we never delete something we did not make.
fn remove_stale_socket(path: &Path) -> Result<(), ApiError> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(ApiError::Probe { path: path.into(), source });
        }
    };
    if !meta.file_type().is_socket() {
        return Err(ApiError::NotASocket { path: path.into() });
    }
    match std::os::unix::net::UnixStream::connect(path) {
        Ok(_) => Err(ApiError::AlreadyListening { path: path.into() }),
        Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
            tracing::info!(socket = %path.display(), "removing stale socket");
            std::fs::remove_file(path).map_err(|source| ApiError::RemoveStale { path: path.into(), source })
        }
        Err(source) => Err(ApiError::Probe { path: path.into(), source }),
    }
}

impl ApiServer {
    pub fn socket_path(&self) -> &Path {
        &self.socket_path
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
        if let Some(id) = self.socket_id.take() {
            let ours = std::fs::symlink_metadata(&self.socket_path).map(|m| (m.dev(), m.ino()) == id).unwrap_or(false);
            if ours && let Err(e) = std::fs::remove_file(&self.socket_path) {
                tracing::warn!(socket = %self.socket_path.display(), "cannot remove socket: {e}");
            }
        }
    }
}

impl Drop for ApiServer {
    fn drop(&mut self) {
        self.stop_now();
    }
}

/// Decrements the live-client count when a connection task ends, however it ends.
struct ClientSlot(Rc<Cell<usize>>);

impl Drop for ClientSlot {
    fn drop(&mut self) {
        self.0.set(self.0.get().saturating_sub(1));
    }
}

async fn serve(listener: UnixListener, shared: Shared, mut stop: tokio::sync::oneshot::Receiver<()>) {
    let shared = Rc::new(RefCell::new(shared));
    let active = Rc::new(Cell::new(0usize));
    loop {
        tokio::select! {
            // Fires on shutdown, and also if the ApiServer vanished without sending.
            _ = &mut stop => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    if active.get() >= MAX_CLIENTS {
                        tracing::warn!("refusing client: {MAX_CLIENTS} already connected");
                        tokio::task::spawn_local(refuse_busy(stream));
                        continue;
                    }
                    active.set(active.get() + 1);
                    let slot = ClientSlot(Rc::clone(&active));
                    tokio::task::spawn_local(connection(stream, Rc::clone(&shared), slot));
                }
                Err(e) => {
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            },
        }
    }
    tracing::debug!("API stopped accepting");
}

async fn refuse_busy(mut stream: UnixStream) {
    let reply =
        error_reply(&Value::Null, code::BUSY, &format!("too many clients ({MAX_CLIENTS} connected); try again later"));
    let line = format!("{reply}\n");
    let _ = tokio::time::timeout(WRITE_TIMEOUT, stream.write_all(line.as_bytes())).await;
    let _ = stream.shutdown().await;
}

async fn connection(stream: UnixStream, shared: Rc<RefCell<Shared>>, _slot: ClientSlot) {
    let (read_half, mut write_half) = stream.into_split();
    let mut lines = LineReader::new(tokio::io::BufReader::new(read_half), MAX_LINE_BYTES);
    loop {
        let reply = match lines.next_line().await {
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
                Ok(s) => answer(s, &shared),
            },
        };
        let line = format!("{reply}\n");
        match tokio::time::timeout(WRITE_TIMEOUT, write_half.write_all(line.as_bytes())).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::debug!("client write failed: {e}");
                break;
            }
            Err(_) => {
                tracing::warn!("client did not read its reply in time; closing");
                break;
            }
        }
    }
}

/// Answers one request: reads the latest snapshot, parses, and pushes an accepted command.
fn answer(line: &str, shared: &RefCell<Shared>) -> Value {
    let mut shared = shared.borrow_mut();
    let Shared { status, commands, limits } = &mut *shared;
    let (reply, command) = handle_request(line, status.read(), limits);
    match command {
        Some(command) => match commands.push(command) {
            Ok(()) => reply,
            Err(rtrb::PushError::Full(_)) => {
                let id = reply.get("id").cloned().unwrap_or(Value::Null);
                error_reply(&id, code::BUSY, "command queue is full; the control thread has not caught up, try again")
            }
        },
        None => reply,
    }
}

enum ReadLine {
    Line(Vec<u8>),
    /// The line passed the limit; the rest of it will be skipped before the next line.
    TooLarge,
    /// End of stream. A partial last line without a newline is dropped, not executed: the
    /// client went away mid-request.
    Eof,
}

/// Reads newline-terminated lines with a length bound, never buffering more than the bound.
struct LineReader<R> {
    inner: R,
    max: usize,
    buf: Vec<u8>,
    discarding: bool,
}

impl<R: AsyncBufRead + Unpin> LineReader<R> {
    fn new(inner: R, max: usize) -> Self {
        Self { inner, max, buf: Vec::new(), discarding: false }
    }

    async fn next_line(&mut self) -> io::Result<ReadLine> {
        loop {
            let available = self.inner.fill_buf().await?;
            if available.is_empty() {
                self.buf.clear();
                return Ok(ReadLine::Eof);
            }
            let newline = available.iter().position(|&b| b == b'\n');
            let take = newline.unwrap_or(available.len());
            if self.discarding {
                self.inner.consume(newline.map_or(take, |i| i + 1));
                if newline.is_some() {
                    self.discarding = false;
                }
                continue;
            }
            if self.buf.len() + take > self.max {
                self.buf.clear();
                self.discarding = true;
                // Leave the bytes to the discarding branch, which also finds the newline.
                return Ok(ReadLine::TooLarge);
            }
            self.buf.extend_from_slice(&available[..take]);
            match newline {
                Some(i) => {
                    self.inner.consume(i + 1);
                    if self.buf.last() == Some(&b'\r') {
                        self.buf.pop();
                    }
                    return Ok(ReadLine::Line(std::mem::take(&mut self.buf)));
                }
                None => self.inner.consume(take),
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Client
// ---------------------------------------------------------------------------------------------

/// A blocking client for one connection. One request is outstanding at a time.
#[derive(Debug)]
pub struct Client {
    reader: BufReader<std::os::unix::net::UnixStream>,
    writer: std::os::unix::net::UnixStream,
    next_id: u64,
    /// Set after a timeout or a broken reply: a late reply could still arrive and be taken for
    /// the answer to the next request, so the connection is not used again.
    poisoned: bool,
}

impl Client {
    /// Connects with a read timeout of [`CLIENT_TIMEOUT`].
    pub fn connect(path: &Path) -> Result<Client, ApiError> {
        let connect_error = |source| ApiError::Connect { path: path.into(), source };
        let stream = std::os::unix::net::UnixStream::connect(path).map_err(connect_error)?;
        stream.set_read_timeout(Some(CLIENT_TIMEOUT)).map_err(connect_error)?;
        stream.set_write_timeout(Some(CLIENT_TIMEOUT)).map_err(connect_error)?;
        let writer = stream.try_clone().map_err(connect_error)?;
        Ok(Client { reader: BufReader::new(stream), writer, next_id: 1, poisoned: false })
    }

    /// Changes the read and write timeout.
    pub fn set_timeout(&mut self, timeout: Duration) -> Result<(), ApiError> {
        self.reader.get_ref().set_read_timeout(Some(timeout)).map_err(ApiError::Io)?;
        self.writer.set_write_timeout(Some(timeout)).map_err(ApiError::Io)
    }

    /// Sends one request and returns the reply as the daemon sent it, `"ok": false` included.
    pub fn request(&mut self, req: &Value) -> Result<Value, ApiError> {
        if self.poisoned {
            return Err(ApiError::BadReply("connection unusable after an earlier timeout or bad reply".into()));
        }
        let result = self.exchange(req);
        if matches!(result, Err(ApiError::Timeout | ApiError::BadReply(_) | ApiError::Io(_))) {
            self.poisoned = true;
        }
        result
    }

    fn exchange(&mut self, req: &Value) -> Result<Value, ApiError> {
        let line = format!("{req}\n");
        self.writer.write_all(line.as_bytes()).map_err(map_io_error)?;
        let mut reply = String::new();
        let n = self.reader.read_line(&mut reply).map_err(map_io_error)?;
        if n == 0 {
            return Err(ApiError::Closed);
        }
        if !reply.ends_with('\n') {
            return Err(ApiError::Closed);
        }
        serde_json::from_str(&reply).map_err(|e| ApiError::BadReply(e.to_string()))
    }

    /// Sends a request with a fresh `id`, checks the echo and turns `"ok": false` into
    /// [`ApiError::Refused`].
    fn call(&mut self, mut fields: Map<String, Value>) -> Result<Value, ApiError> {
        let id = self.next_id;
        self.next_id += 1;
        fields.insert("id".into(), json!(id));
        let reply = self.request(&Value::Object(fields))?;
        if reply.get("id") != Some(&json!(id)) {
            self.poisoned = true;
            return Err(ApiError::BadReply(format!("reply id does not match request id {id}")));
        }
        check_ok(reply)
    }

    /// The `status` object (see [`status_json`]).
    pub fn status(&mut self) -> Result<Value, ApiError> {
        let mut req = Map::new();
        req.insert("cmd".into(), json!("status"));
        let mut reply = self.call(req)?;
        match reply.get_mut("status") {
            Some(status @ Value::Object(_)) => Ok(status.take()),
            _ => Err(ApiError::BadReply("status reply has no status object".into())),
        }
    }

    /// Commands a move to `target_rad` and returns the target the daemon accepted.
    pub fn move_to(&mut self, target_rad: f64) -> Result<f64, ApiError> {
        let mut req = Map::new();
        req.insert("cmd".into(), json!("move"));
        req.insert("position".into(), json!(target_rad));
        req.insert("unit".into(), json!("rad"));
        let reply = self.call(req)?;
        reply
            .get("target_rad")
            .and_then(Value::as_f64)
            .ok_or_else(|| ApiError::BadReply("move reply has no target_rad".into()))
    }

    /// The daemon's `version` reply: `(protocol, version)`.
    pub fn version(&mut self) -> Result<(u64, String), ApiError> {
        let mut req = Map::new();
        req.insert("cmd".into(), json!("version"));
        let reply = self.call(req)?;
        let protocol = reply.get("protocol").and_then(Value::as_u64);
        let version = reply.get("version").and_then(Value::as_str);
        match (protocol, version) {
            (Some(p), Some(v)) => Ok((p, v.to_owned())),
            _ => Err(ApiError::BadReply("version reply lacks protocol or version".into())),
        }
    }
}

/// Passes an `"ok": true` reply through and turns an error reply into [`ApiError::Refused`].
pub fn check_ok(reply: Value) -> Result<Value, ApiError> {
    match reply.get("ok") {
        Some(Value::Bool(true)) => Ok(reply),
        Some(Value::Bool(false)) => {
            let error = reply.get("error");
            let field = |name: &str| error.and_then(|e| e.get(name)).and_then(Value::as_str).unwrap_or("?").to_owned();
            Err(ApiError::Refused { code: field("code"), message: field("message") })
        }
        _ => Err(ApiError::BadReply("reply has no boolean \"ok\"".into())),
    }
}

fn map_io_error(e: io::Error) -> ApiError {
    match e.kind() {
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => ApiError::Timeout,
        io::ErrorKind::BrokenPipe
        | io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::UnexpectedEof => ApiError::Closed,
        _ => ApiError::Io(e),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::telemetry::{DriveStatus, Mode};
    use proptest::prelude::*;
    use std::os::unix::net::UnixStream as StdStream;
    use std::sync::atomic::{AtomicU32, Ordering};
    use tandem_drivers::cia402::State402;

    const LIMITS: ApiLimits =
        ApiLimits { position_min_rad: -std::f64::consts::PI, position_max_rad: std::f64::consts::PI };

    fn enabled() -> StatusSnapshot {
        let mut s = StatusSnapshot {
            cycle: 42,
            t_ns: 1_000_000,
            axis_state: AxisState::Enabled,
            mode: Mode::PreloadBias,
            output_position_rad: 0.25,
            target_position_rad: 0.5,
            setpoint_rad: 0.3,
            delta_rad: 0.01,
            in_position: false,
            n_drives: 2,
            missed_frames_total: 3,
            recorder_dropped: 4,
            ..Default::default()
        };
        s.drives[0] = DriveStatus { node_id: 1, position_rad: 0.24, torque_nm: 1.5, state: State402::default(), last_emcy: 0 };
        s.drives[1] = DriveStatus { node_id: 2, position_rad: 0.26, torque_nm: -1.5, state: State402::default(), last_emcy: 0 };
        s
    }

    fn req(line: &str) -> (Value, Option<Command>) {
        handle_request(line, &enabled(), &LIMITS)
    }

    fn error_code(reply: &Value) -> &str {
        assert_eq!(reply["ok"], false, "{reply}");
        reply["error"]["code"].as_str().unwrap()
    }

    fn error_message(reply: &Value) -> &str {
        reply["error"]["message"].as_str().unwrap()
    }

    #[test]
    fn move_in_degrees_is_accepted_and_echoes_id() {
        let (reply, cmd) = req(r#"{"id":"a1","cmd":"move","position":30.0,"unit":"deg"}"#);
        let target = 30f64.to_radians();
        assert_eq!(reply, json!({"ok": true, "id": "a1", "target_rad": target}));
        assert_eq!(cmd, Some(Command::move_to(target)));
    }

    #[test]
    fn move_in_radians_and_at_the_limits_is_accepted() {
        let (reply, cmd) = req(r#"{"cmd":"move","position":-0.5,"unit":"rad"}"#);
        assert_eq!(reply["ok"], true);
        assert_eq!(reply["id"], Value::Null);
        assert_eq!(cmd, Some(Command::move_to(-0.5)));
        for edge in [LIMITS.position_min_rad, LIMITS.position_max_rad] {
            let line = json!({"cmd": "move", "position": edge, "unit": "rad"}).to_string();
            let (reply, cmd) = req(&line);
            assert_eq!(reply["ok"], true, "{reply}");
            assert_eq!(cmd, Some(Command::move_to(edge)));
        }
    }

    #[test]
    fn move_out_of_range() {
        for line in [
            r#"{"id":1,"cmd":"move","position":181,"unit":"deg"}"#,
            r#"{"id":1,"cmd":"move","position":-3.2,"unit":"rad"}"#,
            r#"{"id":1,"cmd":"move","position":1e300,"unit":"deg"}"#,
        ] {
            let (reply, cmd) = req(line);
            assert_eq!(error_code(&reply), "out_of_range", "{line}");
            assert_eq!(reply["id"], 1);
            assert!(error_message(&reply).contains("limits"));
            assert_eq!(cmd, None);
        }
    }

    #[test]
    fn move_refused_when_not_enabled_names_the_state() {
        let mut s = enabled();
        s.axis_state = AxisState::Faulted;
        let (reply, cmd) = handle_request(r#"{"id":5,"cmd":"move","position":1,"unit":"deg"}"#, &s, &LIMITS);
        assert_eq!(error_code(&reply), "not_enabled");
        assert!(error_message(&reply).contains("faulted"));
        assert_eq!(reply["id"], 5);
        assert_eq!(cmd, None);
    }

    #[test]
    fn bad_request_names_the_field() {
        let cases = [
            (r#"{"position":1,"unit":"deg"}"#, "`cmd`"),
            (r#"{"cmd":7}"#, "`cmd`"),
            (r#"{"cmd":"move","unit":"deg"}"#, "`position`"),
            (r#"{"cmd":"move","position":"30","unit":"deg"}"#, "`position`"),
            (r#"{"cmd":"move","position":30}"#, "`unit`"),
            (r#"{"cmd":"move","position":30,"unit":5}"#, "`unit`"),
            (r#"{"cmd":"move","position":30,"unit":"grad"}"#, "`unit`"),
            (r#"{"cmd":"move","position":30,"unit":"deg","speed":2}"#, "\"speed\""),
            (r#"{"cmd":"status","verbose":true}"#, "\"verbose\""),
            (r#"[1,2]"#, "object"),
            (r#""status""#, "object"),
        ];
        for (line, field) in cases {
            let (reply, cmd) = req(line);
            assert_eq!(error_code(&reply), "bad_request", "{line}");
            assert!(error_message(&reply).contains(field), "{line}: {}", error_message(&reply));
            assert_eq!(cmd, None);
        }
    }

    #[test]
    fn bad_json_and_unknown_cmd() {
        let (reply, _) = req(r#"{"cmd":"status""#);
        assert_eq!(error_code(&reply), "bad_json");
        assert_eq!(reply["id"], Value::Null);
        let (reply, _) = req("");
        assert_eq!(error_code(&reply), "bad_json");
        let (reply, cmd) = req(r#"{"id":[1],"cmd":"launch"}"#);
        assert_eq!(error_code(&reply), "unknown_cmd");
        assert_eq!(reply["id"], json!([1]));
        assert!(error_message(&reply).contains("launch"));
        assert_eq!(cmd, None);
    }

    #[test]
    fn error_messages_are_one_line() {
        let reply = error_reply(&Value::Null, "bad_json", "a\nb\r\nc");
        assert_eq!(error_message(&reply), "a b  c");
    }

    #[test]
    fn status_reply_holds_the_contract_fields() {
        let (reply, cmd) = req(r#"{"id":9,"cmd":"status"}"#);
        assert_eq!(cmd, None);
        assert_eq!(reply["ok"], true);
        assert_eq!(reply["id"], 9);
        let s = &reply["status"];
        for key in [
            "cycle",
            "t_ns",
            "axis_state",
            "mode",
            "output_position_rad",
            "target_position_rad",
            "setpoint_rad",
            "delta_rad",
            "in_position",
            "last_fault",
            "missed_frames_total",
            "recorder_dropped",
            "drives",
        ] {
            assert!(s.get(key).is_some(), "status lacks {key}");
        }
        assert_eq!(s["axis_state"], "enabled");
        assert_eq!(s["mode"], "preload_bias");
        assert_eq!(s["cycle"], 42);
        assert_eq!(s["output_position_rad"], 0.25);
        assert_eq!(s["last_fault"], Value::Null);
        let drives = s["drives"].as_array().unwrap();
        assert_eq!(drives.len(), 2);
        assert_eq!(drives[1]["node_id"], 2);
        assert_eq!(drives[1]["torque_nm"], -1.5);
        assert_eq!(drives[0]["state"], State402::default().name());
    }

    #[test]
    fn status_json_fault_and_odd_values() {
        let mut s = enabled();
        s.last_fault = Some((2, FaultCode::DriveFault { emcy_code: 0x2310 }));
        s.n_drives = 200; // more than MAX_DRIVES: clamped, not a panic
        s.delta_rad = f64::NAN;
        let j = status_json(&s);
        assert_eq!(j["last_fault"], json!({"node_id": 2, "code": "drive_fault", "emcy_code": 0x2310}));
        assert_eq!(j["drives"].as_array().unwrap().len(), MAX_DRIVES);
        assert_eq!(j["delta_rad"], Value::Null);
        s.last_fault = Some((0, FaultCode::EncoderTimeout));
        assert_eq!(status_json(&s)["last_fault"], json!({"node_id": 0, "code": "encoder_timeout"}));
    }

    #[test]
    fn version_reply() {
        let (reply, cmd) = req(r#"{"cmd":"version"}"#);
        assert_eq!(cmd, None);
        assert_eq!(reply, json!({"ok": true, "id": null, "protocol": 1, "version": env!("CARGO_PKG_VERSION")}));
    }

    #[test]
    fn parse_angle_units() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(parse_angle("30deg").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle("30 deg").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle("30°").unwrap(), 30f64.to_radians()));
        assert!(close(parse_angle(" -5.5deg ").unwrap(), (-5.5f64).to_radians()));
        assert!(close(parse_angle("0.52rad").unwrap(), 0.52));
        assert!(close(parse_angle("1e-3 rad").unwrap(), 0.001));
        assert_eq!(parse_angle("30").unwrap_err(), "give a unit: 30deg or 0.52rad");
        for bad in ["", "deg", "abc", "30 grad", "infdeg", "NaN rad", "3 0deg"] {
            assert!(parse_angle(bad).is_err(), "{bad:?}");
        }
    }

    proptest! {
        #[test]
        fn any_string_gets_a_reply_with_ok(line in any::<String>()) {
            let (reply, cmd) = req(&line);
            prop_assert!(reply.get("ok").and_then(Value::as_bool).is_some());
            if cmd.is_some() {
                prop_assert_eq!(&reply["ok"], &Value::Bool(true));
            }
        }

        #[test]
        fn json_like_requests_are_answered_and_moves_stay_in_limits(
            cmd in prop_oneof![Just("move".to_owned()), Just("status".to_owned()), Just("version".to_owned()), "[a-z]{0,6}"],
            position in prop_oneof![any::<f64>().prop_map(|p| json!(p)), Just(json!("1")), Just(Value::Null)],
            unit in prop_oneof![Just("deg".to_owned()), Just("rad".to_owned()), "[a-z°]{0,4}"],
            id in any::<Option<i64>>(),
            state in 0u8..5,
        ) {
            let mut s = enabled();
            s.axis_state = [AxisState::Starting, AxisState::Enabled, AxisState::Faulted,
                AxisState::ShuttingDown, AxisState::Disabled][usize::from(state)];
            let mut obj = json!({"cmd": cmd, "position": position, "unit": unit});
            if let Some(id) = id {
                obj["id"] = json!(id);
            }
            let (reply, command) = handle_request(&obj.to_string(), &s, &LIMITS);
            prop_assert!(reply["ok"].is_boolean());
            prop_assert_eq!(&reply["id"], &id.map_or(Value::Null, |i| json!(i)));
            if let Some(Command::Move { target_rad, .. }) = command {
                prop_assert!(target_rad.is_finite());
                prop_assert!((LIMITS.position_min_rad..=LIMITS.position_max_rad).contains(&target_rad));
                prop_assert_eq!(s.axis_state, AxisState::Enabled);
            }
        }

        #[test]
        fn parse_angle_never_panics(s in any::<String>()) {
            if let Ok(rad) = parse_angle(&s) {
                prop_assert!(rad.is_finite());
            }
        }
    }

    // -- socket tests ---------------------------------------------------------------------

    fn temp_socket(name: &str) -> PathBuf {
        static N: AtomicU32 = AtomicU32::new(0);
        let dir = std::env::temp_dir().join(format!(
            "tandem-api-test-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        dir.join(name)
    }

    struct Harness {
        server: Option<ApiServer>,
        input: triple_buffer::Input<StatusSnapshot>,
        commands: rtrb::Consumer<Command>,
        path: PathBuf,
    }

    impl Drop for Harness {
        fn drop(&mut self) {
            drop(self.server.take());
            if let Some(dir) = self.path.parent() {
                let _ = std::fs::remove_dir_all(dir);
            }
        }
    }

    fn start(capacity: usize) -> Harness {
        let path = temp_socket("tandemd.sock");
        let (mut input, output) = triple_buffer::triple_buffer(&StatusSnapshot::default());
        input.write(enabled());
        let (producer, commands) = rtrb::RingBuffer::new(capacity);
        let server = spawn(&path, output, producer, LIMITS).unwrap();
        Harness { server: Some(server), input, commands, path }
    }

    fn raw_line(stream: &mut BufReader<StdStream>) -> Value {
        let mut line = String::new();
        stream.read_line(&mut line).unwrap();
        serde_json::from_str(&line).unwrap()
    }

    #[test]
    fn socket_round_trip() {
        let mut h = start(4);
        let mut client = Client::connect(&h.path).unwrap();

        let status = client.status().unwrap();
        assert_eq!(status["axis_state"], "enabled");
        assert_eq!(status["drives"].as_array().unwrap().len(), 2);

        let target = client.move_to(0.75).unwrap();
        assert_eq!(target, 0.75);
        assert_eq!(h.commands.pop(), Ok(Command::move_to(0.75)));

        // Malformed input gets an error and the connection stays usable.
        let reply = client.request(&json!("not an object")).unwrap();
        assert_eq!(reply["error"]["code"], "bad_request");
        client.writer.write_all(b"{nope\n").unwrap();
        let mut line = String::new();
        client.reader.read_line(&mut line).unwrap();
        assert!(line.contains("bad_json"), "{line}");
        client.writer.write_all(b"\n\xff\xfe\n").unwrap();
        line.clear();
        client.reader.read_line(&mut line).unwrap();
        assert!(line.contains("bad_json"), "{line}");

        // The newest snapshot is what the next request sees.
        let mut s = enabled();
        s.axis_state = AxisState::Faulted;
        h.input.write(s);
        match client.move_to(0.1) {
            Err(ApiError::Refused { code, message }) => {
                assert_eq!(code, "not_enabled");
                assert!(message.contains("faulted"));
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(client.status().unwrap()["axis_state"], "faulted");
        assert_eq!(client.version().unwrap(), (1, env!("CARGO_PKG_VERSION").into()));
        assert!(h.commands.pop().is_err());

        h.server.take().unwrap().shutdown();
        assert!(!h.path.exists(), "shutdown removes the socket file");
    }

    #[test]
    fn socket_file_mode_is_0660() {
        let h = start(1);
        let mode = std::fs::metadata(&h.path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o660, "{mode:o}");
    }

    #[test]
    fn full_command_ring_replies_busy() {
        let mut h = start(1);
        let mut client = Client::connect(&h.path).unwrap();
        client.move_to(0.1).unwrap();
        match client.move_to(0.2) {
            Err(ApiError::Refused { code, .. }) => assert_eq!(code, "busy"),
            other => panic!("{other:?}"),
        }
        assert_eq!(h.commands.pop(), Ok(Command::move_to(0.1)));
        assert_eq!(client.move_to(0.3).unwrap(), 0.3);
    }

    #[test]
    fn long_line_is_too_large_and_the_rest_discarded() {
        let h = start(1);
        let stream = StdStream::connect(&h.path).unwrap();
        stream.set_read_timeout(Some(CLIENT_TIMEOUT)).unwrap();
        let mut writer = stream.try_clone().unwrap();
        let mut reader = BufReader::new(stream);
        // Exactly at the limit is fine (it is just bad JSON).
        let mut at_limit = vec![b' '; MAX_LINE_BYTES];
        at_limit.push(b'\n');
        writer.write_all(&at_limit).unwrap();
        // A blank line gets no reply, so send a real one to see where we are.
        writer.write_all(b"{\"id\":1,\"cmd\":\"version\"}\n").unwrap();
        assert_eq!(raw_line(&mut reader)["id"], 1);

        let mut huge = vec![b'x'; 3 * MAX_LINE_BYTES];
        huge.extend_from_slice(b"{\"cmd\":\"move\"}\n{\"id\":2,\"cmd\":\"status\"}\n");
        writer.write_all(&huge).unwrap();
        assert_eq!(raw_line(&mut reader)["error"]["code"], "too_large");
        let reply = raw_line(&mut reader);
        assert_eq!(reply["id"], 2, "only the long line was dropped: {reply}");
        assert_eq!(reply["ok"], true);
    }

    #[test]
    fn too_many_clients_get_busy_and_the_rest_keep_working() {
        let h = start(1);
        let mut clients: Vec<Client> = (0..MAX_CLIENTS).map(|_| Client::connect(&h.path).unwrap()).collect();
        // Each answered request proves the server has counted that connection.
        for c in &mut clients {
            c.status().unwrap();
        }
        let extra = StdStream::connect(&h.path).unwrap();
        extra.set_read_timeout(Some(CLIENT_TIMEOUT)).unwrap();
        let mut extra = BufReader::new(extra);
        assert_eq!(raw_line(&mut extra)["error"]["code"], "busy");
        let mut rest = String::new();
        assert_eq!(extra.read_line(&mut rest).unwrap(), 0, "then closed");

        // A slot frees up when a client leaves.
        drop(clients.pop());
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        loop {
            let mut c = Client::connect(&h.path).unwrap();
            if c.status().is_ok() {
                break;
            }
            assert!(std::time::Instant::now() < deadline, "slot never freed");
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(clients[0].status().is_ok());
    }

    #[test]
    fn client_leaving_mid_request_harms_nothing() {
        let mut h = start(2);
        {
            let mut s = StdStream::connect(&h.path).unwrap();
            s.write_all(br#"{"cmd":"move","position":10,"unit":"de"#).unwrap();
        }
        {
            // Leaves without reading its reply.
            let mut s = StdStream::connect(&h.path).unwrap();
            s.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
        }
        let mut client = Client::connect(&h.path).unwrap();
        assert!(client.status().is_ok());
        assert!(h.commands.pop().is_err(), "the cut-off move never ran");
    }

    #[test]
    fn stale_socket_is_replaced_but_live_one_and_other_files_are_not() {
        let path = temp_socket("stale.sock");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        drop(std::os::unix::net::UnixListener::bind(&path).unwrap());
        assert!(path.exists());

        let new_server = |p: &Path| {
            let (_, output) = triple_buffer::triple_buffer(&enabled());
            let (producer, _) = rtrb::RingBuffer::new(1);
            spawn(p, output, producer, LIMITS)
        };
        let server = new_server(&path).unwrap();
        Client::connect(&path).unwrap().status().unwrap();

        match new_server(&path) {
            Err(e @ ApiError::AlreadyListening { .. }) => {
                assert_eq!(e.to_string(), format!("another tandemd is already listening on {}", path.display()))
            }
            other => panic!("{other:?}"),
        }
        // The refused second server must not have removed the first one's socket.
        Client::connect(&path).unwrap().status().unwrap();
        drop(server);
        assert!(!path.exists());

        let file = temp_socket("plain-file");
        std::fs::create_dir_all(file.parent().unwrap()).unwrap();
        std::fs::write(&file, b"keep me").unwrap();
        assert!(matches!(new_server(&file), Err(ApiError::NotASocket { .. })));
        assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
        for p in [&path, &file] {
            std::fs::remove_dir_all(p.parent().unwrap()).unwrap();
        }
    }

    #[test]
    fn api_thread_is_named() {
        let h = start(1);
        let name = h.server.as_ref().and_then(|s| s.thread.as_ref()).and_then(|t| t.thread().name().map(str::to_owned));
        assert_eq!(name.as_deref(), Some("tandem-api"));
    }

    #[test]
    fn client_reports_a_missing_socket() {
        let path = temp_socket("absent.sock");
        match Client::connect(&path) {
            Err(e @ ApiError::Connect { .. }) => {
                assert!(e.to_string().contains(&path.display().to_string()));
            }
            other => panic!("{other:?}"),
        }
    }
}
