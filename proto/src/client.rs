//! The blocking client for one connection (std only): `tandemctl` and the integration tests.
//!
//! One request is outstanding at a time; stream messages (telemetry, events) that arrive while
//! it waits for a reply are kept for [`Client::next_message`].

use std::collections::VecDeque;
use std::io::{self, BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::de::DeserializeOwned;
use serde_json::{Map, Value, json};

use crate::reply::{self, StatusReply};
use crate::request::{ConfigFormat, Request};
use crate::{ConfigJson, Status};

/// Default read timeout of [`Client`].
pub const CLIENT_TIMEOUT: Duration = Duration::from_secs(2);
/// Stream messages a [`Client`] keeps while it waits for a reply; older ones are dropped.
const CLIENT_PENDING_MAX: usize = 4096;

/// What can go wrong talking to the daemon.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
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

/// A blocking client for one connection.
#[derive(Debug)]
pub struct Client {
    reader: BufReader<UnixStream>,
    writer: UnixStream,
    next_id: u64,
    pending: VecDeque<Value>,
    /// Set after a timeout or a broken reply: a late reply could still arrive and be taken for
    /// the answer to the next request, so the connection is not used again.
    poisoned: bool,
    /// The axis every request names (`"axis"`), unless the request names one itself.
    axis: Option<String>,
}

impl Client {
    /// Connects with a read timeout of [`CLIENT_TIMEOUT`].
    pub fn connect(path: &Path) -> Result<Client, ApiError> {
        let connect_error = |source| ApiError::Connect { path: path.into(), source };
        let stream = UnixStream::connect(path).map_err(connect_error)?;
        stream.set_read_timeout(Some(CLIENT_TIMEOUT)).map_err(connect_error)?;
        stream.set_write_timeout(Some(CLIENT_TIMEOUT)).map_err(connect_error)?;
        let writer = stream.try_clone().map_err(connect_error)?;
        Ok(Client {
            reader: BufReader::new(stream),
            writer,
            next_id: 1,
            pending: VecDeque::new(),
            poisoned: false,
            axis: None,
        })
    }

    /// Name `axis` in every request from now on (a daemon running several axes needs one for
    /// most commands; `None`: name none).
    pub fn with_axis(mut self, axis: Option<String>) -> Self {
        self.axis = axis;
        self
    }

    /// The axis every request names, if any.
    pub fn axis(&self) -> Option<&str> {
        self.axis.as_deref()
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
        let named;
        let req = match (&self.axis, req) {
            (Some(axis), Value::Object(m)) if !m.contains_key("axis") => {
                let mut m = m.clone();
                m.insert("axis".into(), json!(axis));
                named = Value::Object(m);
                &named
            }
            _ => req,
        };
        let result = self.exchange(req);
        if matches!(result, Err(ApiError::Timeout | ApiError::BadReply(_) | ApiError::Io(_))) {
            self.poisoned = true;
        }
        result
    }

    fn read_value(&mut self) -> Result<Value, ApiError> {
        let mut line = String::new();
        let n = self.reader.read_line(&mut line).map_err(map_io_error)?;
        if n == 0 || !line.ends_with('\n') {
            return Err(ApiError::Closed);
        }
        serde_json::from_str(&line).map_err(|e| ApiError::BadReply(e.to_string()))
    }

    fn exchange(&mut self, req: &Value) -> Result<Value, ApiError> {
        let line = format!("{req}\n");
        if let Err(e) = self.writer.write_all(line.as_bytes()) {
            // A refused connection (`forbidden`, `busy`) is closed right after its one line;
            // that line is still worth more than the broken pipe.
            return self.read_value().map_err(|_| map_io_error(e));
        }
        loop {
            let v = self.read_value()?;
            if v.get("ok").is_some() {
                return Ok(v);
            }
            if self.pending.len() >= CLIENT_PENDING_MAX {
                self.pending.pop_front();
            }
            self.pending.push_back(v);
        }
    }

    /// The next stream message (`telemetry` or `event`), waiting up to the read timeout. Read
    /// it as a [`crate::StreamMessage`] with `serde_json::from_value` when typed.
    pub fn next_message(&mut self) -> Result<Value, ApiError> {
        if let Some(v) = self.pending.pop_front() {
            return Ok(v);
        }
        loop {
            let v = self.read_value()?;
            if v.get("ok").is_none() {
                return Ok(v);
            }
        }
    }

    /// Sends `cmd` with `fields` and a fresh `id`, checks the echo and turns `"ok": false`
    /// into [`ApiError::Refused`].
    pub fn call(&mut self, cmd: &str, fields: Value) -> Result<Value, ApiError> {
        let mut req = match fields {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        req.insert("cmd".into(), json!(cmd));
        self.call_value(req)
    }

    /// Sends a typed request with a fresh `id`; as [`Client::call`].
    pub fn send(&mut self, req: &Request) -> Result<Value, ApiError> {
        match req.to_line_value(&Value::Null) {
            Value::Object(m) => self.call_value(m),
            _ => Err(ApiError::BadReply("request did not serialise to an object".into())),
        }
    }

    /// Sends a typed request and reads the ok reply's body as `T`.
    pub fn send_typed<T: DeserializeOwned>(&mut self, req: &Request) -> Result<T, ApiError> {
        let reply = self.send(req)?;
        reply::body(&reply).map_err(|e| ApiError::BadReply(format!("{} reply: {e}", req.cmd())))
    }

    fn call_value(&mut self, mut req: Map<String, Value>) -> Result<Value, ApiError> {
        let id = self.next_id;
        self.next_id += 1;
        req.insert("id".into(), json!(id));
        let reply = self.request(&Value::Object(req))?;
        // A connection-level refusal (`busy` with too many clients, `forbidden`) comes before
        // any request is read, so it carries no id.
        if reply.get("id") == Some(&Value::Null) && reply.get("ok") == Some(&Value::Bool(false)) {
            self.poisoned = true;
            return check_ok(reply);
        }
        if reply.get("id") != Some(&json!(id)) {
            self.poisoned = true;
            return Err(ApiError::BadReply(format!("reply id does not match request id {id}")));
        }
        check_ok(reply)
    }

    /// The `status` object, untyped (as the daemon sent it).
    pub fn status(&mut self) -> Result<Value, ApiError> {
        let mut reply = self.call("status", json!({}))?;
        match reply.get_mut("status") {
            Some(status @ Value::Object(_)) => Ok(status.take()),
            _ => Err(ApiError::BadReply("status reply has no status object".into())),
        }
    }

    /// The `status` object, typed.
    pub fn get_status(&mut self) -> Result<Status, ApiError> {
        self.send_typed::<StatusReply>(&Request::Status {}).map(|r| r.status)
    }

    /// The effective config (`config` in format `json`), typed, and its source.
    pub fn get_config(&mut self) -> Result<ConfigJson, ApiError> {
        let reply: reply::ConfigReply = self.send_typed(&Request::Config { format: Some(ConfigFormat::Json) })?;
        serde_json::from_value(reply.config).map_err(|e| ApiError::BadReply(format!("config reply: {e}")))
    }

    /// Commands a move to `target_rad` and returns the target the daemon accepted.
    pub fn move_to(&mut self, target_rad: f64) -> Result<f64, ApiError> {
        let req = Request::Move { position: target_rad, unit: crate::Unit::Rad, velocity: None, acceleration: None };
        self.send_typed::<reply::MoveReply>(&req).map(|r| r.target_rad)
    }

    /// Starts a subscription; messages then come from [`Client::next_message`].
    pub fn subscribe(&mut self, rate_hz: f64, events: bool) -> Result<Value, ApiError> {
        self.send(&Request::Subscribe { rate_hz: Some(rate_hz), events: Some(events) })
    }

    /// The daemon's `version` reply: `(protocol, version)`.
    pub fn version(&mut self) -> Result<(u64, String), ApiError> {
        let reply = self.call("version", json!({}))?;
        let protocol = reply.get("protocol").and_then(Value::as_u64);
        let version = reply.get("version").and_then(Value::as_str);
        match (protocol, version) {
            (Some(p), Some(v)) => Ok((p, v.to_owned())),
            _ => Err(ApiError::BadReply("version reply lacks protocol or version".into())),
        }
    }

    /// Raw access for tests that send bytes the protocol must survive.
    pub fn raw_writer(&mut self) -> &mut UnixStream {
        &mut self.writer
    }

    /// Raw access to the reading side, for the same tests.
    pub fn raw_reader(&mut self) -> &mut BufReader<UnixStream> {
        &mut self.reader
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
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn check_ok_turns_errors_into_refusals() {
        assert!(check_ok(json!({"ok": true, "id": 1})).is_ok());
        match check_ok(json!({"ok": false, "id": 1, "error": {"code": "busy", "message": "m"}})) {
            Err(ApiError::Refused { code, message }) => assert_eq!((code.as_str(), message.as_str()), ("busy", "m")),
            other => panic!("{other:?}"),
        }
        assert!(matches!(check_ok(json!({"id": 1})), Err(ApiError::BadReply(_))));
    }

    #[test]
    fn client_reports_a_missing_socket() {
        let path = std::env::temp_dir().join(format!("tandem-proto-absent-{}.sock", std::process::id()));
        match Client::connect(&path) {
            Err(e @ ApiError::Connect { .. }) => assert!(e.to_string().contains(&path.display().to_string())),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_typed_request_goes_out_with_an_id_and_comes_back_typed() {
        let (a, b) = UnixStream::pair().unwrap();
        let server = std::thread::spawn(move || {
            let mut r = BufReader::new(b.try_clone().unwrap());
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            let req: Value = serde_json::from_str(&line).unwrap();
            let mut w = b;
            // A stream message first: kept for next_message.
            writeln!(w, r#"{{"id":"s","dropped":0,"event":{{"kind":"target","target_rad":1.0,"cycle":1,"t_ns":2}}}}"#)
                .unwrap();
            let reply = json!({"ok": true, "id": req["id"], "target_rad": req["position"],
                "velocity_limit_rad_s": 1.0, "accel_limit_rad_s2": 2.0});
            writeln!(w, "{reply}").unwrap();
            req
        });
        let writer = a.try_clone().unwrap();
        let mut c = Client {
            reader: BufReader::new(a),
            writer,
            next_id: 1,
            pending: VecDeque::new(),
            poisoned: false,
            axis: None,
        };
        assert_eq!(c.move_to(0.5).unwrap(), 0.5);
        let req = server.join().unwrap();
        assert_eq!(req, json!({"id": 1, "cmd": "move", "position": 0.5, "unit": "rad"}));
        let m: crate::StreamMessage = serde_json::from_value(c.next_message().unwrap()).unwrap();
        assert!(
            matches!(m, crate::StreamMessage::Event(e) if e.event.kind == crate::EventKind::Target { target_rad: 1.0 })
        );
    }
}
