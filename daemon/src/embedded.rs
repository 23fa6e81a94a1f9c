//! The embedded emulator: with no `[bus]` in the config, the daemon runs the plant of the
//! config's `[plant]` section in its own control thread, on an in-memory bus, advanced exactly
//! to each cycle's SYNC. The daemon still speaks only CANopen frames to it.
//!
//! Not part of `crate::cycle`: it is one adapter plugged into the runner (its bus and its
//! [`CoSim`]), built only with the `sim` feature; the cycle must not depend on it.

use tandem_drivers::{CanBus, MemBus, MemEndpoint};
use tandem_sim::config::{PlantConfig, plant_from_file_text, render};
use tandem_sim::emulator::Emulator;

use crate::config::{Config, ConfigError};
use crate::cycle::clock::Clock;
use crate::cycle::{CoSim, RunError, Runner};

/// The emulator and its bus endpoint.
#[derive(Debug)]
pub struct EmbeddedSim {
    emu: Emulator,
    bus: MemEndpoint,
    /// Daemon clock at the first poll: the emulator's time zero.
    epoch_ns: Option<u64>,
}

impl EmbeddedSim {
    pub fn emulator(&self) -> &Emulator {
        &self.emu
    }

    pub fn emulator_mut(&mut self) -> &mut Emulator {
        &mut self.emu
    }

    /// Put a fault in force (fault injection from tests).
    pub fn inject(&mut self, fault: tandem_sim::faults::Fault) {
        let Self { emu, bus, .. } = self;
        emu.inject(fault, &mut |f| {
            let _ = bus.send(&f);
        });
        self.apply_bus_faults();
    }

    /// A frame another node puts on the bus (a second master, a service tool): the emulated
    /// devices take it as they take the daemon's. Tests send an NMT reset with it to make a
    /// device reboot mid-run.
    pub fn from_other_node(&mut self, frame: &tandem_drivers::Frame) {
        let Self { emu, bus, .. } = self;
        emu.on_frame(frame, &mut |f| {
            let _ = bus.send(&f);
        });
    }

    /// End every injected fault.
    pub fn clear_faults(&mut self) {
        self.emu.clear_faults();
        self.apply_bus_faults();
    }

    fn apply_bus_faults(&mut self) {
        let (tx_full, bus_off) = self.emu.bus_faults();
        self.bus.set_tx_queue_full(tx_full);
        self.bus.set_bus_off(bus_off);
    }
}

impl CoSim for EmbeddedSim {
    fn poll(&mut self, now_ns: u64) {
        let epoch = *self.epoch_ns.get_or_insert(now_ns);
        let sent_by = now_ns;
        let now_ns = now_ns.saturating_sub(epoch);
        // Bus faults model the daemon's controller: the emulated devices still send.
        self.bus.set_tx_queue_full(false);
        self.bus.set_bus_off(false);
        let Self { emu, bus, .. } = self;
        let mut out = |f| {
            let _ = bus.send(&f);
        };
        emu.advance_to(now_ns, &mut out);
        if bus.is_timed() {
            // A bus with a bit rate: the devices listen while the wire carries what was sent by
            // now, each frame arriving at its end-of-frame time and each reply queued then. The
            // SYNC ends the catch-up: the TPDOs it triggers reach the daemon while it waits.
            while let Some(rx) = bus.recv_sent_by(sent_by) {
                emu.on_frame(&rx.frame, &mut |f| {
                    let _ = bus.send(&f);
                });
                if rx.frame.standard_id() == Some(tandem_drivers::cia301::cob::SYNC) {
                    break;
                }
            }
        } else {
            while let Some(frame) = bus.try_recv() {
                emu.on_frame(&frame, &mut |f| {
                    // Replies go out at once; the daemon reads them in this same cycle.
                    let _ = bus.send(&f);
                });
            }
        }
        self.apply_bus_faults();
    }
}

/// Parse the config's `[plant]` and check it matches the axis it is to emulate.
pub fn plant_for(cfg: &Config) -> Result<PlantConfig, ConfigError> {
    let plant = plant_from_file_text(&cfg.text).map_err(|e| ConfigError(render(&cfg.source, &cfg.text, &e)))?;
    let axis = &cfg.axis;
    if plant.drives.len() != axis.drives.len() {
        return Err(ConfigError(format!(
            "{}: plant.drives has {} drives but axis.drives has {}",
            cfg.source,
            plant.drives.len(),
            axis.drives.len()
        )));
    }
    for (p, a) in plant.drives.iter().zip(&axis.drives) {
        if p.node_id != a.node_id || (p.gear_ratio - a.gear_ratio).abs() > 1e-9 {
            return Err(ConfigError(format!(
                "{}: plant drive node {} (gear {}) does not match axis drive node {} (gear {})",
                cfg.source, p.node_id, p.gear_ratio, a.node_id, a.gear_ratio
            )));
        }
    }
    if plant.encoder_node_id != axis.output_encoder.node_id {
        return Err(ConfigError(format!(
            "{}: plant.encoder.node_id {} does not match axis.output_encoder.node_id {}",
            cfg.source, plant.encoder_node_id, axis.output_encoder.node_id
        )));
    }
    Ok(plant)
}

/// A runner on the embedded emulator. `seed` overrides the plant's seed when given.
pub fn runner<C: Clock>(
    cfg: &Config,
    clock: C,
    seed: Option<u64>,
) -> Result<Runner<MemEndpoint, C, EmbeddedSim>, RunError> {
    let mut plant = plant_for(cfg).map_err(|e| RunError::Plant(e.0))?;
    if let Some(s) = seed {
        plant.seed = s;
    }
    let bus = MemBus::new();
    runner_on(cfg, clock, &plant, &bus)
}

/// A runner on the embedded emulator, on a given bus (so tests can tap it).
pub fn runner_on<C: Clock>(
    cfg: &Config,
    clock: C,
    plant: &PlantConfig,
    bus: &MemBus,
) -> Result<Runner<MemEndpoint, C, EmbeddedSim>, RunError> {
    crate::cycle::runner::check_eds(cfg)?;
    Runner::new(cfg, bus.endpoint(), clock, sim_on(plant, bus)?)
}

/// The emulator of `plant` on `bus`, for a runner on a bus of the caller's (a test double
/// wrapping another endpoint of `bus`).
pub fn sim_on(plant: &PlantConfig, bus: &MemBus) -> Result<EmbeddedSim, RunError> {
    let emu = Emulator::new(plant).map_err(RunError::Plant)?;
    // Each emulated device has its own controller: their frames arbitrate by identifier.
    let mut ep = bus.endpoint();
    ep.set_tx_order(tandem_drivers::TxOrder::ById);
    Ok(EmbeddedSim { emu, bus: ep, epoch_ns: None })
}

/// The nodes of `cfg`'s axis: its drives and its output encoder.
pub fn axis_nodes(cfg: &Config) -> Vec<u8> {
    let mut nodes: Vec<u8> = cfg.axis.drives.iter().map(|d| d.node_id).collect();
    nodes.push(cfg.axis.output_encoder.node_id);
    nodes
}

/// Several axes on one embedded bus, in one group (`cycle::group`): each axis's plant is
/// emulated on the bus the group reads, as its own devices. The first config's `[daemon]`
/// gives the daemon's node and heartbeat. Returns the bus too, so tests can tap it.
pub fn group<C: Clock + 'static>(
    cfgs: &[&Config],
    clock: C,
) -> Result<(crate::cycle::group::BusGroup<MemEndpoint, C, EmbeddedSim>, MemBus), RunError> {
    use crate::cycle::group::BusGroup;
    let first = cfgs.first().ok_or(RunError::Group("no axes"))?;
    let master =
        tandem_drivers::units::NodeId::new(first.daemon.node_id).map_err(|_| RunError::Node(first.daemon.node_id))?;
    let bus = MemBus::new();
    let mut g = BusGroup::new(bus.endpoint(), clock, cfgs.len(), master, first.daemon.heartbeat_ms);
    for cfg in cfgs {
        let plant = plant_for(cfg).map_err(|e| RunError::Plant(e.0))?;
        crate::cycle::runner::check_eds(cfg)?;
        let sim = sim_on(&plant, &bus)?;
        g.add_axis(&axis_nodes(cfg), |port, clock| Runner::new(cfg, port, clock, sim))?;
    }
    Ok((g, bus))
}
