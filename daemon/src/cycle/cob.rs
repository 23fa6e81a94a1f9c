//! The CAN identifiers (COB-IDs) of one axis, seen from the daemon: what it sends, and the
//! kernel receive filters for what it listens to. One list, used by `tandemd` for its socket and
//! by the vcan tier's wire cross-check, so the two cannot drift apart. Beside the runner because
//! it changes with the frames the runner sends and handles; depends only on the config.

use tandem_drivers::IdFilter;

use crate::config::Config;

/// What the daemon listens to: EMCY (0x080), TPDO1 (0x180), SDO replies (0x580) and heartbeats
/// (0x700) of each drive; EMCY, TPDO2 (0x280), SDO replies and heartbeats of the output encoder.
/// Everything else on the bus is dropped by the kernel before the daemon sees it.
pub fn receive_filters(cfg: &Config) -> Vec<IdFilter> {
    let mut f = Vec::new();
    for d in &cfg.axis.drives {
        let id = u16::from(d.node_id);
        for base in [0x080, 0x180, 0x580, 0x700] {
            f.push(IdFilter::exact(base + id));
        }
    }
    let e = u16::from(cfg.axis.output_encoder.node_id);
    for base in [0x080, 0x280, 0x580, 0x700] {
        f.push(IdFilter::exact(base + e));
    }
    f
}

/// What only the daemon sends: NMT (0x000), SYNC (0x080), its heartbeat (0x700 + own id), and
/// per device SDO requests (0x600 + node), per drive RPDO1 (0x200 + node).
pub fn transmit_ids(cfg: &Config) -> Vec<u32> {
    let master = u32::from(cfg.daemon.node_id);
    let enc = u32::from(u16::from(cfg.axis.output_encoder.node_id));
    let mut tx = vec![0x000, 0x080, 0x700 + master, 0x600 + enc];
    for d in &cfg.axis.drives {
        let n = u32::from(u16::from(d.node_id));
        tx.push(0x200 + n);
        tx.push(0x600 + n);
    }
    tx
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use tandem_drivers::Frame;

    #[test]
    fn the_embedded_axis_hears_its_devices_and_nothing_else() {
        let cfg = Config::embedded().unwrap();
        let f = receive_filters(&cfg);
        let hears = |id: u16| f.iter().any(|x| x.matches(&Frame::new(id, &[0; 8]).unwrap()));
        for id in [0x181, 0x182, 0x081, 0x581, 0x701, 0x28A, 0x58A, 0x70A, 0x08A] {
            assert!(hears(id), "{id:03X}");
        }
        for id in [0x185, 0x183, 0x18A, 0x201, 0x7FF, 0x000] {
            assert!(!hears(id), "{id:03X}");
        }
        let tx = transmit_ids(&cfg);
        for id in [0x000, 0x080, 0x201, 0x202, 0x601, 0x602, 0x60A] {
            assert!(tx.contains(&id), "{id:03X}");
        }
        assert!(tx.contains(&(0x700 + u32::from(cfg.daemon.node_id))));
    }
}
