//! The emulator's real-time factor in stepped mode: simulated seconds per wall second for 2, 4
//! and 8 drives at the default plant's 100 µs substep, with the devices answering SYNC.
//!
//!     cargo bench -p tandem-sim --bench emulator

use criterion::{Criterion, criterion_group, criterion_main};
use tandem_drivers::Frame;
use tandem_drivers::cia301::{self, NmtCommand};
use tandem_sim::config::plant_from_file_text;
use tandem_sim::emulator::Emulator;

fn plant_text(n: usize) -> String {
    let base = include_str!("../../config/sim.toml");
    let start = base.find("[[plant.drives]]").unwrap_or(base.len());
    let end = base.find("[plant.encoder]").unwrap_or(base.len());
    let mut drives = String::new();
    for k in 0..n {
        drives.push_str(&format!(
            "[[plant.drives]]\nnode_id = {}\ngear_ratio = 20.0\nencoder_counts_per_rev = 360\nrated_torque_nm = 0.25\nmax_torque_permille = 2000\n\n",
            k + 1
        ));
    }
    format!("{}{}{}", &base[..start], drives, &base[end..])
}

fn emulator(c: &mut Criterion) {
    for n in [2usize, 4, 8] {
        let cfg = match plant_from_file_text(&plant_text(n)) {
            Ok(c) => c,
            Err(e) => panic!("{}", e.message),
        };
        let mut emu = match Emulator::new(&cfg) {
            Ok(e) => e,
            Err(e) => panic!("{e}"),
        };
        let mut sink = |_f: Frame| {};
        emu.on_frame(&cia301::encode_nmt(NmtCommand::Start, None), &mut sink);
        let sync = cia301::encode_sync(None);
        let mut t_ns = 0u64;
        // One iteration = one 1 ms cycle of plant time.
        c.bench_function(&format!("emulator_1ms_cycle/{n}_drives"), |b| {
            b.iter(|| {
                t_ns += 1_000_000;
                emu.advance_to(t_ns, &mut sink);
                emu.on_frame(&sync, &mut sink);
            })
        });
    }
}

criterion_group!(benches, emulator);
criterion_main!(benches);
