//! Transitions: the axis's way between states without a step in torque. The CiA 402 enable
//! controlwords, the torque and preload ramps (in after enable, out before disable, out and in
//! around a mode change) and the torque slew limit with its bumpless release. Works on the
//! control law's preload scale and mode; knows nothing of the bus, the supervision or the
//! records (the runner sends what it returns and records the events).

use tandem_drivers::cia402::{self, Controlword, State402};

use crate::control::Controller;
use crate::telemetry::{AxisState, MAX_DRIVES, Mode};

/// Most cycles the torque slew limit stays on after a ramp, waiting for the law's torque.
pub const SLEW_GRACE_CYCLES: u32 = 20;

/// A transition in progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ramp {
    None,
    /// Torque and preload ramp in after enable.
    In,
    /// Torque and preload ramp out before disable.
    Out,
    /// Preload ramps out, then the law switches to `single`.
    ToSingle,
    /// The law switched to a preload mode; the preload ramps in.
    PreloadIn,
    /// The torque alone ramps in: what was left of [`Ramp::In`] when a degrade to `single`
    /// cut it short.
    TorqueIn,
}

/// The transitions of one axis.
#[derive(Debug, Clone)]
pub struct Transitions {
    n: usize,
    /// Fraction of a ramp done per cycle (1 = no ramp).
    ramp_step: f64,
    torque_limit_nm: [f64; MAX_DRIVES],
    ramp: Ramp,
    /// Scale of the law's torque (0 to 1, ramped).
    torque_scale: f64,
    /// The torque slew limit is on (during and right after transitions).
    slew: bool,
    /// Cycles the slew limit may still stay on after its ramp ended.
    slew_grace: u32,
    /// Offset left when a slew limit ends, fading to zero (bumpless release).
    transfer_nm: [f64; MAX_DRIVES],
    /// The exact torque last sent to each drive (not the quantised one), so the slew limit
    /// stays exact.
    last_cmd_nm: [f64; MAX_DRIVES],
    last_cw: [u16; MAX_DRIVES],
    /// In `Enabling`: the drives are still being stepped through CiA 402 (false once they are
    /// all in Operation enabled and the torque ramps in).
    enabling_drives: bool,
    enable_started_ns: u64,
}

impl Transitions {
    pub fn new(n: usize, ramp_step: f64, torque_limit_nm: [f64; MAX_DRIVES]) -> Self {
        Self {
            n: n.min(MAX_DRIVES),
            ramp_step,
            torque_limit_nm,
            ramp: Ramp::None,
            torque_scale: 0.0,
            slew: false,
            slew_grace: 0,
            transfer_nm: [0.0; MAX_DRIVES],
            last_cmd_nm: [0.0; MAX_DRIVES],
            last_cw: [0; MAX_DRIVES],
            enabling_drives: false,
            enable_started_ns: 0,
        }
    }

    pub fn ramp(&self) -> Ramp {
        self.ramp
    }

    /// The slew limit is on.
    pub fn slewing(&self) -> bool {
        self.slew
    }

    pub fn torque_scale(&self) -> f64 {
        self.torque_scale
    }

    pub fn enabling_drives(&self) -> bool {
        self.enabling_drives
    }

    /// When the enable sequence started.
    pub fn enable_started_ns(&self) -> u64 {
        self.enable_started_ns
    }

    pub fn last_cmd_nm(&self) -> &[f64; MAX_DRIVES] {
        &self.last_cmd_nm
    }

    /// The CiA 402 enable sequence starts (after `enable` or `fault_reset`).
    pub fn start_enabling(&mut self, now_ns: u64) {
        self.enabling_drives = true;
        self.enable_started_ns = now_ns;
        self.ramp = Ramp::None;
        self.torque_scale = 0.0;
    }

    /// Every drive is in Operation enabled: the torque and the preload ramp in, limited.
    pub fn drives_enabled(&mut self) {
        self.enabling_drives = false;
        self.torque_scale = 0.0;
        self.ramp = Ramp::In;
        self.slew = true;
    }

    /// The torque and the preload ramp out before the drives are disabled.
    pub fn start_disabling(&mut self) {
        self.ramp = Ramp::Out;
        self.slew = true;
    }

    /// Torque off at once (stop all): no ramp, no limit.
    pub fn stop(&mut self) {
        self.ramp = Ramp::None;
        self.slew = false;
    }

    /// The preload ramps out, then the law goes to `single` (a drive was lost).
    pub fn to_single(&mut self) {
        self.ramp = Ramp::ToSingle;
        self.slew = true;
    }

    /// Change the law's mode to `mode` with the preload ramped, never stepped; `healthy`
    /// drives carry the axis. False when the change is refused or there is nothing to change.
    pub fn change_mode(
        &mut self,
        ctl: &mut Controller,
        mode: Mode,
        axis: AxisState,
        healthy: usize,
        encoder_lost: bool,
    ) -> bool {
        // The law is still in its preload mode while the preload ramps out towards `single`:
        // asking for that mode again turns the ramp back.
        let turn_back = self.ramp == Ramp::ToSingle && mode == ctl.mode();
        if !matches!(axis, AxisState::Enabled | AxisState::Degraded) || (mode == ctl.mode() && !turn_back) {
            return false;
        }
        if mode != Mode::Single && (healthy < 2 || (mode == Mode::PreloadBias && encoder_lost)) {
            return false;
        }
        if turn_back {
            self.ramp = Ramp::PreloadIn;
        } else if mode == Mode::Single {
            self.ramp = Ramp::ToSingle;
        } else {
            // Between `preload` and `preload_bias` the eps stay: the preload carries on from
            // where it is (only delta restarts, under the slew limit). From `single` it ramps
            // in from zero.
            let scale = if ctl.mode() == Mode::Single { 0.0 } else { ctl.preload_scale() };
            ctl.set_mode(mode);
            ctl.set_preload_scale(scale);
            self.ramp = Ramp::PreloadIn;
        }
        self.slew = true;
        true
    }

    /// The controlword that moves drive `i` one step towards Operation enabled; from Fault,
    /// a rising edge of bit 7 (0x0000, then 0x0080).
    pub fn enable_controlword(&self, i: usize, state: State402) -> Controlword {
        if state.is_fault() {
            if self.last_cw[i] & Controlword::FAULT_RESET.0 != 0 {
                Controlword::DISABLE_VOLTAGE
            } else {
                Controlword::FAULT_RESET
            }
        } else {
            cia402::next_controlword(state, true)
        }
    }

    /// One cycle of the disable ramp: true once the torque is out and every drive was last
    /// sent zero (the ramp and the limit then end).
    pub fn ramp_out(&mut self, ctl: &mut Controller) -> bool {
        let step = self.ramp_step;
        self.torque_scale = (self.torque_scale - step).max(0.0);
        ctl.set_preload_scale((ctl.preload_scale() - step).max(0.0));
        let done = self.torque_scale == 0.0 && self.last_cmd_nm.iter().all(|t| *t == 0.0);
        if done {
            self.ramp = Ramp::None;
            self.slew = false;
        }
        done
    }

    /// One cycle of the ramp in progress. True when the enable ramp-in ended in this cycle.
    pub fn advance_ramp(&mut self, ctl: &mut Controller) -> bool {
        let step = self.ramp_step;
        match self.ramp {
            Ramp::In => {
                self.torque_scale = (self.torque_scale + step).min(1.0);
                let scale = (ctl.preload_scale() + step).min(1.0);
                ctl.set_preload_scale(scale);
                if self.torque_scale >= 1.0 && scale >= 1.0 {
                    self.ramp = Ramp::None;
                    return true;
                }
            }
            Ramp::PreloadIn => {
                let scale = (ctl.preload_scale() + step).min(1.0);
                ctl.set_preload_scale(scale);
                if scale >= 1.0 {
                    self.ramp = Ramp::None;
                }
            }
            Ramp::ToSingle => {
                let scale = (ctl.preload_scale() - step).max(0.0);
                ctl.set_preload_scale(scale);
                // A degrade during the ramp-in: the torque goes on ramping in, or the drive
                // left would carry the axis at a fraction of its torque for good.
                self.torque_scale = (self.torque_scale + step).min(1.0);
                if scale <= 0.0 {
                    ctl.set_mode_bumpless(Mode::Single, &self.last_cmd_nm);
                    self.ramp = if self.torque_scale < 1.0 { Ramp::TorqueIn } else { Ramp::None };
                    // The other drives' torque falls to zero here: limited, even if a move
                    // released the limit earlier in the ramp.
                    self.slew = true;
                }
            }
            Ramp::TorqueIn => {
                self.torque_scale = (self.torque_scale + step).min(1.0);
                if self.torque_scale >= 1.0 {
                    self.ramp = Ramp::None;
                }
            }
            Ramp::Out | Ramp::None => {}
        }
        false
    }

    /// The torque for drive `i` that wants `wanted_nm` under `cw`: with the fading offset, or
    /// slew-limited while the limit is on. True in `.1` when the limit held it back.
    pub fn limit(&self, i: usize, cw: Controlword, wanted_nm: f64) -> (f64, bool) {
        if self.slew && cw == Controlword::ENABLE_OPERATION {
            let max_step = self.torque_limit_nm[i] * self.ramp_step;
            let last = self.last_cmd_nm[i];
            let torque_nm = wanted_nm.clamp(last - max_step, last + max_step);
            (torque_nm, (wanted_nm - torque_nm).abs() > 0.0)
        } else if cw == Controlword::ENABLE_OPERATION {
            (wanted_nm + self.transfer_nm[i], false)
        } else {
            // Disable voltage, a lost member, the enable sequence: no torque rides on these.
            (wanted_nm, false)
        }
    }

    /// Drive `i` was sent `cw` with `torque_nm` (what [`Transitions::limit`] gave).
    pub fn sent(&mut self, i: usize, cw: Controlword, torque_nm: f64) {
        self.last_cmd_nm[i] = if cw == Controlword::ENABLE_OPERATION { torque_nm } else { 0.0 };
        self.last_cw[i] = cw.0;
    }

    /// After the cycle's RPDOs. The slew limit holds only while the profile is at rest. A
    /// transition that starts or comes to a switch in motion, or a move that starts in one, is
    /// limited for that one cycle; then what the limit holds back becomes an offset fading at
    /// the ramp's rate, while the ramp goes on in the preload and torque scales (which step by
    /// its limit at most). Rate-limiting a moving position loop makes it lag, then overshoot
    /// into a following-error fault (a move sent during a mode change's ramp did). At rest,
    /// after a ramp, the limit stays until the law's torque is reached (`settled`), for at most
    /// SLEW_GRACE_CYCLES; the disable ramp at rest keeps it to the end.
    pub fn end_cycle(
        &mut self,
        moving: bool,
        disabling: bool,
        settled: bool,
        law_nm: &[f64; MAX_DRIVES],
        carrying: [bool; MAX_DRIVES],
    ) {
        let at_rest_release = self.ramp == Ramp::None && !disabling;
        if self.slew && (moving || at_rest_release) {
            self.slew_grace = self.slew_grace.saturating_sub(1);
            if moving || settled || self.slew_grace == 0 {
                self.release_slew(law_nm, carrying);
            }
        } else {
            self.slew_grace = SLEW_GRACE_CYCLES;
        }
        // The offset left by a release fades at the ramp's rate.
        for i in 0..self.n {
            let fade = self.torque_limit_nm[i] * self.ramp_step;
            let t = self.transfer_nm[i];
            self.transfer_nm[i] = if t.abs() <= fade { 0.0 } else { t - fade * t.signum() };
        }
    }

    /// An experiment's own torques go out (`cycle::experiment`): no fading offset rides on them.
    pub fn clear_transfer(&mut self) {
        self.transfer_nm = [0.0; MAX_DRIVES];
    }

    /// The law takes over from an experiment's torques without a step: the difference fades at
    /// the ramp's rate, as after a slew limit.
    pub fn hand_back(&mut self, law_nm: &[f64; MAX_DRIVES], carrying: [bool; MAX_DRIVES]) {
        self.release_slew(law_nm, carrying);
    }

    /// End the slew limit without a step: the difference between what was sent and what the
    /// law wants becomes an offset that fades at the ramp's rate.
    fn release_slew(&mut self, law_nm: &[f64; MAX_DRIVES], carrying: [bool; MAX_DRIVES]) {
        self.slew = false;
        for (i, law) in law_nm.iter().enumerate().take(self.n) {
            self.transfer_nm[i] = if carrying[i] { self.last_cmd_nm[i] - law * self.torque_scale } else { 0.0 };
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::config::Config;

    const EN: Controlword = Controlword::ENABLE_OPERATION;

    fn law() -> Controller {
        Controller::new(Config::embedded().unwrap().control, 0.0)
    }

    fn limits(nm: f64) -> [f64; MAX_DRIVES] {
        let mut l = [0.0; MAX_DRIVES];
        l[..2].copy_from_slice(&[nm, nm]);
        l
    }

    fn carrying() -> [bool; MAX_DRIVES] {
        let mut c = [false; MAX_DRIVES];
        c[..2].copy_from_slice(&[true, true]);
        c
    }

    fn law_nm(nm: f64) -> [f64; MAX_DRIVES] {
        let mut l = [0.0; MAX_DRIVES];
        l[0] = nm;
        l
    }

    /// A quarter of the ramp per cycle, 10 N m limits.
    fn transitions() -> Transitions {
        Transitions::new(2, 0.25, limits(10.0))
    }

    #[test]
    fn the_ramp_in_takes_its_cycles_then_ends_the_enable() {
        let mut ctl = law();
        let mut t = transitions();
        t.start_enabling(5);
        assert!(t.enabling_drives() && t.enable_started_ns() == 5);
        t.drives_enabled();
        ctl.set_preload_scale(0.0);
        let ends: Vec<bool> = (0..5).map(|_| t.advance_ramp(&mut ctl)).collect();
        assert_eq!(ends, [false, false, false, true, false]);
        assert_eq!((t.torque_scale(), t.ramp()), (1.0, Ramp::None));
    }

    #[test]
    fn the_slew_limit_steps_by_its_share_of_the_limit_and_releases_bumplessly() {
        // 4 N m limit, a quarter per cycle: steps of 1 N m.
        let mut t = Transitions::new(2, 0.25, limits(4.0));
        t.drives_enabled();
        assert_eq!(t.limit(0, EN, 8.0), (1.0, true));
        t.sent(0, EN, 1.0);
        assert_eq!(t.limit(0, EN, 8.0), (2.0, true));
        // Disabled drives are not limited and remember zero.
        assert_eq!(t.limit(1, Controlword::DISABLE_VOLTAGE, 0.0), (0.0, false));
        // Released while moving, at a torque scale of 0.25: the law wants 16 * 0.25 = 4 N m,
        // 1 N m went out; the -3 N m between them is an offset, faded by 1 N m at once.
        t.advance_ramp(&mut law());
        t.end_cycle(true, false, false, &law_nm(16.0), carrying());
        assert!(!t.slewing());
        assert_eq!(t.limit(0, EN, 4.0), (2.0, false));
        t.end_cycle(true, false, false, &law_nm(16.0), carrying());
        assert_eq!(t.limit(0, EN, 4.0), (3.0, false));
    }

    /// The offset a release leaves fades only into enabled torque: a drive sent anything but
    /// Enable operation (Disable voltage after a fault, a lost member, the enable sequence)
    /// gets exactly the torque asked for, zero. Before, the offset was added to every
    /// controlword, so the Disable voltage RPDOs right after a fault carried it (a loaded vcan
    /// run: 53 of them after an overspeed fault).
    #[test]
    fn the_release_offset_never_rides_on_a_disable() {
        let mut t = Transitions::new(2, 0.25, limits(4.0));
        t.drives_enabled();
        t.sent(0, EN, 1.0);
        t.advance_ramp(&mut law());
        t.end_cycle(true, false, false, &law_nm(16.0), carrying());
        // The offset is there for Enable operation...
        assert_eq!(t.limit(0, EN, 4.0), (2.0, false));
        // ...and never for anything else.
        for cw in [Controlword::DISABLE_VOLTAGE, Controlword::SHUTDOWN, Controlword::SWITCH_ON] {
            assert_eq!(t.limit(0, cw, 0.0), (0.0, false), "{cw:?}");
        }
    }

    #[test]
    fn the_disable_ramp_ends_when_every_drive_was_sent_zero() {
        let mut ctl = law();
        let mut t = transitions();
        t.drives_enabled();
        while !t.advance_ramp(&mut ctl) {}
        t.sent(0, EN, 3.0);
        t.start_disabling();
        let mut cycles = 0;
        while !t.ramp_out(&mut ctl) {
            cycles += 1;
            t.sent(0, EN, if cycles >= 6 { 0.0 } else { 3.0 });
        }
        assert_eq!(cycles, 6);
        assert!(!t.slewing() && t.ramp() == Ramp::None);
    }

    #[test]
    fn a_mode_change_ramps_the_preload_and_can_turn_back() {
        let mut ctl = law();
        let mut t = transitions();
        ctl.set_mode(Mode::Preload);
        ctl.set_preload_scale(1.0);
        assert!(!t.change_mode(&mut ctl, Mode::Single, AxisState::Disabled, 2, false), "not enabled");
        assert!(!t.change_mode(&mut ctl, Mode::Preload, AxisState::Enabled, 2, false), "already");
        assert!(t.change_mode(&mut ctl, Mode::Single, AxisState::Enabled, 2, false));
        assert_eq!(t.ramp(), Ramp::ToSingle);
        t.advance_ramp(&mut ctl);
        assert!(t.change_mode(&mut ctl, Mode::Preload, AxisState::Enabled, 2, false), "turns back");
        assert_eq!(t.ramp(), Ramp::PreloadIn);
        assert!(!t.change_mode(&mut ctl, Mode::PreloadBias, AxisState::Enabled, 2, true), "no encoder");
        assert!(!t.change_mode(&mut ctl, Mode::PreloadBias, AxisState::Enabled, 1, false), "one drive");
        while t.ramp() != Ramp::None {
            t.advance_ramp(&mut ctl);
        }
        t.to_single();
        while t.ramp() != Ramp::None {
            t.advance_ramp(&mut ctl);
        }
        assert_eq!(ctl.mode(), Mode::Single);
        assert!(t.slewing(), "the fall of the other drives' torque is limited");
    }

    #[test]
    fn from_fault_the_enable_controlword_gives_a_rising_edge() {
        let mut t = transitions();
        assert_eq!(t.enable_controlword(0, State402::Fault), Controlword::FAULT_RESET);
        t.sent(0, Controlword::FAULT_RESET, 0.0);
        assert_eq!(t.enable_controlword(0, State402::Fault), Controlword::DISABLE_VOLTAGE);
        assert_eq!(
            t.enable_controlword(0, State402::SwitchOnDisabled),
            cia402::next_controlword(State402::SwitchOnDisabled, true)
        );
    }
}
