//! Cost of the frame codecs the control cycle uses every period.
//!
//!     cargo bench -p tandem-drivers --bench codecs

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use tandem_drivers::cia301;
use tandem_drivers::cia402::{DriveRpdo, DriveTpdo, Statusword};
use tandem_drivers::cia406::EncoderTpdo;
use tandem_drivers::units::{EncoderCounts, NodeId, PerMille};

fn codecs(c: &mut Criterion) {
    let node = match NodeId::new(1) {
        Ok(n) => n,
        Err(e) => panic!("{e}"),
    };
    let tpdo = DriveTpdo { statusword: 0x0237, position: EncoderCounts(123_456), torque: PerMille(-250) };
    let tpdo_frame = tpdo.encode(node);
    let rpdo = DriveRpdo { controlword: 0x000F, target_torque: PerMille(333) };
    let enc = EncoderTpdo { position: 65_432 }.encode(node);
    c.bench_function("codec/drive_tpdo_decode+state", |b| {
        b.iter(|| {
            let t = DriveTpdo::decode(black_box(tpdo_frame.payload()));
            black_box(t.map(|t| Statusword(t.statusword).state()))
        })
    });
    c.bench_function("codec/drive_rpdo_encode", |b| b.iter(|| black_box(black_box(rpdo).encode(node))));
    c.bench_function("codec/encoder_tpdo_decode", |b| {
        b.iter(|| black_box(EncoderTpdo::decode(black_box(enc.payload()))))
    });
    c.bench_function("codec/sync_encode", |b| b.iter(|| black_box(cia301::encode_sync(black_box(None)))));
    c.bench_function("codec/classify", |b| b.iter(|| black_box(cia301::classify(black_box(0x182)))));
}

criterion_group!(benches, codecs);
criterion_main!(benches);
