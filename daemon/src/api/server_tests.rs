//! Socket tests of the server: round trips, the socket file, busy and too-large lines, the
//! client limit, clients that leave, stale sockets.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::*;
use crate::api::MAX_CLIENTS;
use crate::api::request::tests::{LIMITS, enabled};
use crate::telemetry::AxisState;
use serde_json::json;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream as StdStream;
use std::sync::atomic::{AtomicU32, Ordering};
use tandem_proto::{ApiError, CLIENT_TIMEOUT, Client};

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
    let server = spawn(Listen::Path(path.clone()), output, producer, ServerSettings::new(LIMITS)).unwrap();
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
    client.raw_writer().write_all(b"{nope\n").unwrap();
    let mut line = String::new();
    client.raw_reader().read_line(&mut line).unwrap();
    assert!(line.contains("bad_json"), "{line}");
    client.raw_writer().write_all(b"\n\xff\xfe\n").unwrap();
    line.clear();
    client.raw_reader().read_line(&mut line).unwrap();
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
        spawn(Listen::Path(p.to_path_buf()), output, producer, ServerSettings::new(LIMITS))
    };
    let server = new_server(&path).unwrap();
    Client::connect(&path).unwrap().status().unwrap();

    match new_server(&path) {
        Err(e @ ServerError::AlreadyListening { .. }) => {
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
    assert!(matches!(new_server(&file), Err(ServerError::NotASocket { .. })));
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
