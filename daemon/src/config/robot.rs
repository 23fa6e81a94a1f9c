//! The robot config: any number of axes, each on one of one or more CAN buses, in one file.
//!
//! ```toml
//! [daemon]            # shared: socket, period, the daemon's node id, clock, recordings
//! [supervision]       # every axis's defaults; an axis overrides keys in [axes.supervision]
//! [api] / [realtime] / [recording]    # shared
//! [robot]
//! on_fault = "stop_all"               # or "own_axis"
//! [[buses]]
//! name = "can0"
//! interface = "can0"                  # SocketCAN; or `embedded = true`: the emulator in process
//! bitrate = 1000000
//! [[axes]]
//! name = "shoulder"                   # [a-z0-9_-]+: an MCAP topic and a CLI argument
//! bus = "can0"
//! mode = "preload_bias"               # and every other key of a one-axis file's [axis]
//! [axes.output_encoder]
//! [[axes.drives]]
//! [axes.control]                      # a one-axis file's [control]
//! [axes.supervision]                  # optional: keys that differ from [supervision]
//! [axes.plant]                        # the emulated plant, on an embedded bus
//! ```
//!
//! Each axis is validated into the one-axis [`Config`] a file with the same content would
//! give, so everything that runs one axis keeps taking a `Config`. Its tables are assembled
//! from the robot file's parse tree (toml's `DeTable`, which keeps every value's span), so a
//! refusal names the robot file and the line of the key as it is written there; its `text`,
//! for the recording and replay, is that one-axis file written out. A file with `[axis]` and
//! no `[[axes]]` (the one-axis form) is read as before, as a robot of one axis.
//!
//! On top of each axis's own checks: unique names, node ids unique per bus (the daemon's own
//! too), a plant for every axis on an embedded bus, and the bus-load budget per bus
//! ([`BUS_BUDGET`]).

use std::borrow::Cow;
use std::ops::Range;
use std::path::Path;

use serde::Deserialize;
use serde::de::IgnoredAny;
use tandem_drivers::config_text::{SpannedError, from_toml_error, render};
use toml::Spanned;
use toml::de::{DeString, DeTable, DeValue};

use super::raw::RawConfig;
use super::{Config, ConfigError, DaemonConfig, EMBEDDED_SIM_TOML};

/// The usable fraction of a period on one bus.
///
/// The bus-limit bench (docs/benchmarks.md, "The bus's limit") runs the daemon's real runner
/// on a bit-timed bus and finds the highest cycle rate that passes at 91.2 % (2 drives) and
/// 89.7 % (4 drives) of the theoretical one, the rate at which [`bits_per_cycle_axes`] fills
/// the whole period. The budget takes the lower figure, 89.7 %, rounded down to the whole
/// percent: no configuration is allowed more of the bus than the bench saw one carry.
pub const BUS_BUDGET: f64 = 0.89;

/// A bus's bit rate when the file gives none (and the embedded emulator's, for the budget).
pub const DEFAULT_BITRATE: u32 = 1_000_000;

/// A validated robot: its buses, and its axes, each a one-axis [`Config`].
#[derive(Debug, Clone)]
pub struct RobotConfig {
    /// Where it came from (a path, or "embedded config/sim.toml").
    pub source: String,
    /// The whole file.
    pub text: String,
    pub buses: Vec<BusSpec>,
    /// In file order; at least one.
    pub axes: Vec<AxisEntry>,
    pub robot: RobotPolicy,
    /// Whether it came from a one-axis file (`[axis]`, no `[[axes]]`).
    pub legacy: bool,
}

/// `[[buses]]`, validated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusSpec {
    pub name: String,
    pub kind: BusKind,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BusKind {
    /// A SocketCAN interface.
    SocketCan { interface: String, bitrate: u32 },
    /// The emulator in process; the bit rate is for the budget (default 1 Mbit/s).
    Embedded { bitrate: u32 },
}

impl BusKind {
    pub fn bitrate(&self) -> u32 {
        match self {
            Self::SocketCan { bitrate, .. } | Self::Embedded { bitrate } => *bitrate,
        }
    }
}

/// One `[[axes]]` entry: its name, the index of its bus in [`RobotConfig::buses`], and its
/// one-axis config (`config.axis.name` is `name`; `config.bus` is the bus's interface, `None`
/// on an embedded bus).
#[derive(Debug, Clone)]
pub struct AxisEntry {
    pub name: String,
    pub bus: usize,
    pub config: Config,
}

/// `[robot] on_fault`: what a fault on one axis does to the others.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotPolicy {
    /// Every axis stops (the default).
    #[default]
    StopAll,
    /// Only the faulted axis stops (by its own `supervision.policy`); the others carry on.
    OwnAxis,
}

/// What one bus carries per period in the worst case.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusLoad {
    pub bits_per_cycle: u32,
    pub period_ns: u64,
    pub bitrate: u32,
    /// Fraction of the period the bits take (1.0 = all of it).
    pub load: f64,
}

/// Worst-case stuffed length of an 11-bit data frame of `len` bytes, intermission included.
fn frame_bits(len: usize) -> u32 {
    tandem_drivers::Frame::from_raw(0x7FF, &[0xFF; 8][..len.min(8)]).map_or(0, |f| f.bit_length(true))
}

/// Worst-case bits on one bus per cycle for axes of these drive counts: one SYNC and one
/// daemon heartbeat (as if it came every cycle) per bus, and per axis of n drives n x (TPDO of
/// 8 bytes + RPDO of 4 bytes) plus the output encoder's 4-byte TPDO. Worst-case bit stuffing,
/// 11-bit ids, intermission included (`config::bits_per_cycle(n)` is this for one axis).
pub fn bits_per_cycle_axes(drive_counts: &[usize]) -> u32 {
    let per_drive = frame_bits(8) + frame_bits(4);
    drive_counts.iter().fold(frame_bits(0) + frame_bits(1), |bits, &n| {
        let n = u32::try_from(n).unwrap_or(u32::MAX);
        bits.saturating_add(n.saturating_mul(per_drive)).saturating_add(frame_bits(4))
    })
}

/// The worst-case load of axes of these drive counts on a bus.
pub(super) fn load_of(drive_counts: &[usize], period_ns: u64, bitrate: u32) -> BusLoad {
    let bits_per_cycle = bits_per_cycle_axes(drive_counts);
    let load = f64::from(bits_per_cycle) * (1e9 / f64::from(bitrate.max(1))) / period_ns.max(1) as f64;
    BusLoad { bits_per_cycle, period_ns, bitrate, load }
}

// ---- the file as written (what `RawConfig` does not already read) ---------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobotFile {
    /// These are read per axis, as a one-axis file's (`RawConfig`).
    #[serde(rename = "daemon")]
    _daemon: IgnoredAny,
    #[serde(default, rename = "supervision")]
    _supervision: Option<IgnoredAny>,
    #[serde(default, rename = "api")]
    _api: Option<IgnoredAny>,
    #[serde(default, rename = "realtime")]
    _realtime: Option<IgnoredAny>,
    #[serde(default, rename = "recording")]
    _recording: Option<IgnoredAny>,
    #[serde(default)]
    robot: RawRobot,
    #[serde(default)]
    buses: Vec<RawBusEntry>,
    axes: Spanned<Vec<RawAxisHead>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobot {
    #[serde(default)]
    on_fault: RobotPolicy,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBusEntry {
    name: Spanned<String>,
    #[serde(default)]
    interface: Option<Spanned<String>>,
    #[serde(default)]
    embedded: Option<Spanned<bool>>,
    #[serde(default)]
    bitrate: Option<Spanned<u32>>,
}

/// The keys of an `[[axes]]` entry only the robot reads; the rest is the axis's `RawAxis`,
/// which refuses unknown keys.
#[derive(Debug, Deserialize)]
struct RawAxisHead {
    name: Spanned<String>,
    bus: Spanned<String>,
}

fn err(msg: impl Into<String>, span: Range<usize>) -> SpannedError {
    SpannedError::new(msg, (!span.is_empty()).then_some(span))
}

/// Axis names become MCAP topic names and command-line arguments.
fn check_axis_name(key: &str, name: &str, span: Range<usize>) -> Result<(), SpannedError> {
    if name.is_empty() {
        return Err(err(format!("{key}: an axis needs a name"), span));
    }
    if !name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-') {
        return Err(err(
            format!(
                "{key}: axis name \"{name}\" may have only a-z, 0-9, _ and - (it names MCAP topics and CLI arguments)"
            ),
            span,
        ));
    }
    Ok(())
}

/// `msg` with the one-axis keys it names (`axis.`, `control.`, `plant.` at the start of a word)
/// as the robot file writes them for axis `i`.
fn rekey(msg: &str, i: usize) -> String {
    let mut out = String::with_capacity(msg.len() + 16);
    let mut rest = msg;
    let mut word_start = true;
    'scan: while let Some(c) = rest.chars().next() {
        if word_start {
            for (from, to) in [("axis.", ""), ("control.", "control."), ("plant.", "plant.")] {
                if let Some(tail) = rest.strip_prefix(from) {
                    out.push_str(&format!("axes[{i}]."));
                    out.push_str(to);
                    rest = tail;
                    word_start = false;
                    continue 'scan;
                }
            }
        }
        word_start = !(c.is_alphanumeric() || c == '_' || c == '.' || c == '[' || c == ']');
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// Where the robot file writes the one-axis key a message starts with (`axis.mode: ...`,
/// `supervision.receive_window_us must ...`), for the messages of checks that carry no span:
/// the axis's own tables first, then the file's shared ones. `None` when the key is not
/// written (a default) or sits in an array (`axis.drives.gear_ratio`).
fn span_of_key(root: &DeTable<'_>, axis: &Spanned<DeValue<'_>>, message: &str) -> Option<Range<usize>> {
    let key = message.split([':', ' ']).next()?;
    let mut parts = key.split('.');
    let first = parts.next()?;
    let rest: Vec<&str> = parts.collect();
    let bases: Vec<&Spanned<DeValue<'_>>> = match first {
        "axis" => vec![axis],
        "control" | "plant" => axis.get_ref().get(first).into_iter().collect(),
        "supervision" => axis.get_ref().get(first).into_iter().chain(root.get(first)).collect(),
        "daemon" | "api" | "realtime" | "recording" => root.get(first).into_iter().collect(),
        _ => Vec::new(),
    };
    bases.into_iter().find_map(|base| {
        rest.iter().try_fold(base, |v, part| v.get_ref().get(*part)).map(|v| v.span()).filter(|s| !s.is_empty())
    })
}

fn de_key<'i>(name: &'static str, span: Range<usize>) -> Spanned<DeString<'i>> {
    Spanned::new(span, Cow::Borrowed(name))
}

/// The tables of a one-axis file for `axis` (an `[[axes]]` entry of `root`), every value with
/// its span in the robot file: `[daemon]`, `[bus]` from `bus` (a SocketCAN `[[buses]]` entry),
/// `[axis]` (the entry minus `bus`, `control`, `plant`, `supervision`), `[control]`,
/// `[supervision]` (the file's, with the axis's own keys over it), `[api]`, `[realtime]`,
/// `[recording]` and `[plant]`.
fn one_axis_tables<'i>(
    root: &DeTable<'i>,
    axis: &Spanned<DeValue<'i>>,
    bus: Option<&Spanned<DeValue<'i>>>,
) -> Spanned<DeTable<'i>> {
    let span = axis.span();
    let mut axis_table = axis.get_ref().as_table().cloned().unwrap_or_default();
    let control = axis_table.remove("control");
    let plant = axis_table.remove("plant");
    let own_supervision = axis_table.remove("supervision");
    axis_table.remove("bus");

    let mut out = DeTable::new();
    let shared = |out: &mut DeTable<'i>, name: &str| {
        if let Some((k, v)) = root.get_key_value(name) {
            out.insert(k.clone(), v.clone());
        }
    };
    shared(&mut out, "daemon");
    if let Some(bus) = bus {
        let mut table = DeTable::new();
        if let Some(entry) = bus.get_ref().as_table() {
            for name in ["interface", "bitrate"] {
                if let Some((k, v)) = entry.get_key_value(name) {
                    table.insert(k.clone(), v.clone());
                }
            }
        }
        out.insert(de_key("bus", bus.span()), Spanned::new(bus.span(), DeValue::Table(table)));
    }
    out.insert(de_key("axis", span.clone()), Spanned::new(span.clone(), DeValue::Table(axis_table)));
    if let Some(c) = control {
        out.insert(de_key("control", c.span()), c);
    }
    let supervision = match (root.get("supervision"), own_supervision) {
        (None, own) => own,
        (Some(file), None) => Some(file.clone()),
        (Some(file), Some(own)) => match (file.get_ref().as_table(), own.get_ref().as_table()) {
            (Some(file_table), Some(own_table)) => {
                let mut merged = file_table.clone();
                for (k, v) in own_table.iter() {
                    merged.insert(k.clone(), v.clone());
                }
                Some(Spanned::new(own.span(), DeValue::Table(merged)))
            }
            // Not a table: the one-axis reader refuses it with its span.
            (None, _) => Some(file.clone()),
            (_, None) => Some(own),
        },
    };
    if let Some(s) = supervision {
        out.insert(de_key("supervision", s.span()), s);
    }
    shared(&mut out, "api");
    shared(&mut out, "realtime");
    shared(&mut out, "recording");
    if let Some(p) = plant {
        out.insert(de_key("plant", p.span()), p);
    }
    Spanned::new(span, out)
}

/// The tables written out as a one-axis file.
fn one_axis_text(source: &str, name: &str, tables: &Spanned<DeTable<'_>>) -> Result<String, SpannedError> {
    let mut table = toml::Table::deserialize(toml::de::Deserializer::from(tables.clone()))
        .map_err(|e| SpannedError::new(format!("axis {name}: {}", e.message()), e.span()))?;
    let mut out = format!("# Axis \"{name}\" of {source}, as a one-axis config.\n");
    // The tables in a one-axis file's order (a `toml::Table` would sort them).
    for key in ["daemon", "bus", "axis", "control", "supervision", "api", "realtime", "recording", "plant"] {
        if let Some(value) = table.remove(key) {
            let one = toml::Table::from_iter([(key.to_string(), value)]);
            let text = toml::to_string(&one)
                .map_err(|e| SpannedError::new(format!("axis {name}: cannot write its one-axis config: {e}"), None))?;
            out.push('\n');
            out.push_str(&text);
        }
    }
    Ok(out)
}

impl RobotConfig {
    /// Read and validate a file.
    pub fn from_path(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError(format!("{}: cannot read config: {e}", path.display())))?;
        Self::from_toml(&path.display().to_string(), &text)
    }

    /// The embedded default: config/sim.toml, one axis.
    pub fn embedded() -> Result<Self, ConfigError> {
        Self::from_toml("embedded config/sim.toml", EMBEDDED_SIM_TOML)
    }

    /// Parse and validate config text, of either form; `source` names it in errors, and
    /// relative paths in it are taken from its directory.
    pub fn from_toml(source: &str, text: &str) -> Result<Self, ConfigError> {
        Self::build(source, text).map_err(|e| ConfigError(render(source, text, &e)))
    }

    /// The axis of this name.
    pub fn axis_index(&self, name: &str) -> Option<usize> {
        self.axes.iter().position(|a| a.name == name)
    }

    /// The axes on bus `bus`, in file order.
    pub fn axes_on(&self, bus: usize) -> impl Iterator<Item = usize> + '_ {
        self.axes.iter().enumerate().filter(move |(_, a)| a.bus == bus).map(|(i, _)| i)
    }

    /// The worst-case load of bus `bus` (within [`BUS_BUDGET`]: larger is refused).
    pub fn bus_load(&self, bus: usize) -> BusLoad {
        let counts: Vec<usize> = self.axes_on(bus).map(|i| self.axes[i].config.axis.drives.len()).collect();
        let bitrate = self.buses.get(bus).map_or(DEFAULT_BITRATE, |b| b.kind.bitrate());
        load_of(&counts, self.daemon().period_ns, bitrate)
    }

    /// `[daemon]`, shared by every axis: every axis's `config.daemon`, `api`, `realtime` and
    /// `recording` come from the same tables. (Only `daemon.pdo_mapping` may differ, when the
    /// file leaves it out: it then follows each axis's devices.)
    pub fn daemon(&self) -> &DaemonConfig {
        // `build` refuses a file without axes.
        &self.axes[0].config.daemon
    }

    fn build(source: &str, text: &str) -> Result<Self, SpannedError> {
        let root = DeTable::parse(text).map_err(|e| from_toml_error(text, &e))?;
        let t = root.get_ref();
        let key_span = |name: &str| t.get_key_value(name).map_or(0..0, |(k, _)| k.span());
        let multi = ["axes", "buses", "robot"].into_iter().find(|k| t.contains_key(*k));
        match (t.contains_key("axis"), multi) {
            (true, Some("axes")) => {
                Err(err("axis: a file has either [axis] (one axis) or [[axes]] (several), not both", key_span("axis")))
            }
            (true, Some(k)) => Err(err(
                format!(
                    "{k}: [robot] and [[buses]] are of the multi-axis form: write the axis as [[axes]] with a `bus` (docs/configuration.md)"
                ),
                key_span(k),
            )),
            (_, Some(_)) => Self::multi_axis(source, text, &root),
            (_, None) => Self::one_axis(source, text, t),
        }
    }

    /// A one-axis file, as [`Config`] reads it: a robot of one axis on one bus, named after
    /// its interface, or "sim" for the embedded emulator.
    fn one_axis(source: &str, text: &str, root: &DeTable<'_>) -> Result<Self, SpannedError> {
        let config = Config::build(source, text)?;
        let name_span = root.get("axis").and_then(|a| a.get_ref().get("name")).map_or(0..0, |n| n.span());
        check_axis_name("axis.name", &config.axis.name, name_span)?;
        let bus = match &config.bus {
            Some(b) => BusSpec {
                name: b.interface.clone(),
                kind: BusKind::SocketCan { interface: b.interface.clone(), bitrate: b.bitrate },
            },
            None => BusSpec { name: "sim".into(), kind: BusKind::Embedded { bitrate: DEFAULT_BITRATE } },
        };
        Ok(Self {
            source: source.to_string(),
            text: text.to_string(),
            buses: vec![bus],
            axes: vec![AxisEntry { name: config.axis.name.clone(), bus: 0, config }],
            robot: RobotPolicy::default(),
            legacy: true,
        })
    }

    fn multi_axis(source: &str, text: &str, root: &Spanned<DeTable<'_>>) -> Result<Self, SpannedError> {
        let file = RawRobotFile::deserialize(toml::de::Deserializer::from(root.clone()))
            .map_err(|e| from_toml_error(text, &e))?;
        let t = root.get_ref();
        let entries = |name: &str| -> Vec<Spanned<DeValue<'_>>> {
            t.get(name).and_then(|v| v.get_ref().as_array()).map(|a| a.iter().cloned().collect()).unwrap_or_default()
        };
        let bus_values = entries("buses");
        let axis_values = entries("axes");

        // The buses.
        if file.buses.is_empty() {
            return Err(err(
                "buses: no [[buses]]: name each bus the axes are on (interface = \"can0\", or embedded = true)",
                file.axes.span(),
            ));
        }
        let mut buses: Vec<BusSpec> = Vec::new();
        for (i, b) in file.buses.iter().enumerate() {
            let name = b.name.get_ref();
            if name.is_empty() {
                return Err(err(format!("buses[{i}].name: a bus needs a name"), b.name.span()));
            }
            if let Some(j) = buses.iter().position(|o| o.name == *name) {
                return Err(err(
                    format!("buses[{i}].name: bus name \"{name}\" is already buses[{j}]'s"),
                    b.name.span(),
                ));
            }
            let bitrate = b.bitrate.as_ref().map_or(DEFAULT_BITRATE, |r| *r.get_ref());
            if bitrate == 0 {
                let span = b.bitrate.as_ref().map_or(0..0, Spanned::span);
                return Err(err(format!("buses[{i}].bitrate must be at least 1 bit/s"), span));
            }
            let kind = match (&b.interface, &b.embedded) {
                (Some(_), Some(e)) => {
                    return Err(err(
                        format!(
                            "buses[{i}]: either `interface` (a CAN interface) or `embedded = true` (the emulator), not both"
                        ),
                        e.span(),
                    ));
                }
                (Some(iface), None) if iface.get_ref().is_empty() => {
                    return Err(err(
                        format!(
                            "buses[{i}].interface is empty: name a CAN interface such as can0, or write embedded = true for the emulator"
                        ),
                        iface.span(),
                    ));
                }
                (Some(iface), None) => BusKind::SocketCan { interface: iface.get_ref().clone(), bitrate },
                (None, Some(e)) if *e.get_ref() => BusKind::Embedded { bitrate },
                (None, _) => {
                    return Err(err(
                        format!(
                            "buses[{i}] \"{name}\": give its CAN interface (interface = \"can0\"), or embedded = true for the emulator in process"
                        ),
                        b.name.span(),
                    ));
                }
            };
            buses.push(BusSpec { name: name.clone(), kind });
        }
        let clock = t.get("daemon").and_then(|d| d.get_ref().get("clock"));
        if let Some(clock) = clock
            && clock.get_ref().as_str() == Some("simulated")
            && let Some((i, b)) = buses.iter().enumerate().find(|(_, b)| matches!(b.kind, BusKind::SocketCan { .. }))
        {
            return Err(err(
                format!(
                    "daemon.clock = \"simulated\" is for the embedded emulator only: buses[{i}] \"{}\" is a CAN bus, which runs in real time (remove the key, or make every bus embedded)",
                    b.name
                ),
                clock.span(),
            ));
        }

        // The axes, each as a one-axis config.
        if file.axes.get_ref().is_empty() {
            return Err(err("axes: at least one axis is needed", file.axes.span()));
        }
        let mut axes: Vec<AxisEntry> = Vec::new();
        // Per bus: the node ids on it, and who has each.
        let mut ids: Vec<Vec<(u8, String)>> = buses.iter().map(|_| Vec::new()).collect();
        for (i, (head, value)) in file.axes.get_ref().iter().zip(&axis_values).enumerate() {
            let name = head.name.get_ref();
            check_axis_name(&format!("axes[{i}].name"), name, head.name.span())?;
            if let Some(j) = axes.iter().position(|a| a.name == *name) {
                return Err(err(
                    format!("axes[{i}].name: axis name \"{name}\" is already axes[{j}]'s"),
                    head.name.span(),
                ));
            }
            let Some(bus) = buses.iter().position(|b| b.name == *head.bus.get_ref()) else {
                let names: Vec<String> = buses.iter().map(|b| format!("\"{}\"", b.name)).collect();
                return Err(err(
                    format!(
                        "axes[{i}].bus: no bus is named \"{}\" (the buses: {})",
                        head.bus.get_ref(),
                        names.join(", ")
                    ),
                    head.bus.span(),
                ));
            };
            let embedded = matches!(buses[bus].kind, BusKind::Embedded { .. });
            if embedded && value.get_ref().get("plant").is_none() {
                return Err(err(
                    format!(
                        "axes[{i}] \"{name}\": it is on the embedded bus \"{}\", which needs the axis's emulated plant in [axes.plant]",
                        buses[bus].name
                    ),
                    head.name.span(),
                ));
            }
            let socketcan = (!embedded).then(|| &bus_values[bus]);
            let tables = one_axis_tables(t, value, socketcan);
            let raw = RawConfig::deserialize(toml::de::Deserializer::from(tables.clone()))
                .map_err(|e| from_toml_error(text, &e))?;
            let mut config = Config::validate(source, text, &raw).map_err(|e| SpannedError {
                span: e.span.or_else(|| span_of_key(t, value, &e.message)).or_else(|| Some(head.name.span())),
                message: rekey(&e.message, i),
            })?;
            for d in &mut config.axis.drives {
                if let Some(e) = &mut d.eds {
                    e.key = rekey(&e.key, i);
                }
            }
            if let Some(e) = &mut config.axis.output_encoder.eds {
                e.key = rekey(&e.key, i);
            }
            config.text = one_axis_text(source, name, &tables)?;

            // Node ids: unique on the bus, across its axes and the daemon's own.
            let on_bus = &mut ids[bus];
            if on_bus.is_empty() {
                on_bus.push((config.daemon.node_id, "daemon.node_id".to_string()));
            }
            let enc = &raw.axis.output_encoder.node_id;
            let mut claims =
                vec![(config.axis.output_encoder.node_id, format!("axes[{i}].output_encoder.node_id"), enc.span())];
            for (j, (d, rd)) in config.axis.drives.iter().zip(raw.axis.drives.get_ref()).enumerate() {
                claims.push((d.node_id, format!("axes[{i}].drives[{j}].node_id"), rd.node_id.span()));
            }
            for (id, key, span) in claims {
                if let Some((_, owner)) = on_bus.iter().find(|(o, _)| *o == id) {
                    return Err(err(
                        format!("{key}: node id {id} on bus \"{}\" is already {owner}'s", buses[bus].name),
                        span,
                    ));
                }
                on_bus.push((id, key));
            }
            axes.push(AxisEntry { name: name.clone(), bus, config });
        }

        let robot = Self {
            source: source.to_string(),
            text: text.to_string(),
            buses,
            axes,
            robot: file.robot.on_fault,
            legacy: false,
        };
        for (b, spec) in robot.buses.iter().enumerate() {
            let name_span = file.buses[b].name.span();
            let on_bus: Vec<usize> = robot.axes_on(b).collect();
            if on_bus.is_empty() {
                return Err(err(format!("buses[{b}] \"{}\": no axis is on it", spec.name), name_span));
            }
            let load = robot.bus_load(b);
            if load.load > BUS_BUDGET {
                let drives: usize = on_bus.iter().map(|&i| robot.axes[i].config.axis.drives.len()).sum();
                return Err(err(
                    format!(
                        "buses[{b}] \"{}\": {} {}, {drives} {} at {} us need {} bits per cycle, {:.0} % of a {} bit/s bus (budget {:.0} %); move axes to another bus, raise the bitrate or daemon.period_us",
                        spec.name,
                        on_bus.len(),
                        if on_bus.len() == 1 { "axis" } else { "axes" },
                        if drives == 1 { "drive" } else { "drives" },
                        load.period_ns / 1000,
                        load.bits_per_cycle,
                        load.load * 100.0,
                        load.bitrate,
                        BUS_BUDGET * 100.0,
                    ),
                    name_span,
                ));
            }
        }
        Ok(robot)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_counts_each_bus_once_and_each_axis_in_full() {
        assert_eq!(bits_per_cycle_axes(&[2]), super::super::bits_per_cycle(2));
        assert_eq!(bits_per_cycle_axes(&[2]), 675);
        // SYNC 55 + heartbeat 65 once; 2 x (135 + 95) + 95 per tandem axis.
        assert_eq!(bits_per_cycle_axes(&[2, 2]), 120 + 2 * 555);
        assert_eq!(bits_per_cycle_axes(&[]), 120);
    }

    #[test]
    fn keys_are_renamed_at_word_starts_only() {
        assert_eq!(rekey("axis.drives.node_id: node id 200", 2), "axes[2].drives.node_id: node id 200");
        assert_eq!(
            rekey("supervision.overspeed_limit_deg_s (1) must be above axis.velocity_limit_deg_s (2)", 0),
            "supervision.overspeed_limit_deg_s (1) must be above axes[0].velocity_limit_deg_s (2)"
        );
        assert_eq!(rekey("control.kp_nm_per_rad must be", 1), "axes[1].control.kp_nm_per_rad must be");
        assert_eq!(rekey("bus.axis.x", 1), "bus.axis.x");
    }

    #[test]
    fn a_key_without_a_span_is_found_where_it_is_written() {
        let text = "[supervision]\nreceive_window_us = 5\n[[axes]]\nmode = 1\n[axes.supervision]\npolicy = 2\n";
        let root = DeTable::parse(text).unwrap();
        let axis = root.get_ref().get("axes").unwrap().get_ref().get(0).unwrap();
        let line = |msg: &str| {
            span_of_key(root.get_ref(), axis, msg).map(|s| tandem_drivers::config_text::line_col(text, s.start).0)
        };
        assert_eq!(line("supervision.receive_window_us must be shorter"), Some(2));
        assert_eq!(line("axis.mode: no"), Some(4));
        assert_eq!(line("supervision.policy: no"), Some(6));
        assert_eq!(line("supervision.preload_ramp_ms: no"), None);
        assert_eq!(line("axis.drives.gear_ratio must"), None);
    }
}
