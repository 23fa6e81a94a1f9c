//! Interface names held inline, so the bus errors that name one stay `Copy` and free of heap
//! data (the control thread meets them). Depends on nothing.

/// A network interface name held inline (Linux caps them at IFNAMSIZ = 16 bytes with the NUL),
/// so a [`BusError`](crate::BusError) naming one stays `Copy`. A longer name is cut at a character boundary.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct IfName {
    bytes: [u8; IfName::MAX],
    len: u8,
}

impl IfName {
    /// The most bytes kept (IFNAMSIZ without the NUL).
    pub const MAX: usize = 15;

    pub fn new(name: &str) -> Self {
        let mut len = name.len().min(Self::MAX);
        while !name.is_char_boundary(len) {
            len -= 1;
        }
        let mut bytes = [0; Self::MAX];
        bytes[..len].copy_from_slice(&name.as_bytes()[..len]);
        // `len` <= MAX = 15: it fits a u8.
        Self { bytes, len: len as u8 }
    }

    pub fn as_str(&self) -> &str {
        // Cut at a character boundary of a `&str` in `new`: always UTF-8.
        std::str::from_utf8(&self.bytes[..usize::from(self.len)]).unwrap_or("")
    }
}

impl From<&str> for IfName {
    fn from(name: &str) -> Self {
        Self::new(name)
    }
}

impl std::fmt::Display for IfName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::fmt::Debug for IfName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Debug::fmt(self.as_str(), f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_kept_up_to_ifnamsiz_and_cut_at_a_character() {
        assert_eq!(IfName::new("can0").as_str(), "can0");
        assert_eq!(IfName::new("a-very-long-interface-name").as_str(), "a-very-long-int");
        assert_eq!(IfName::new("ééééééééé").as_str(), "ééééééé");
        assert_eq!(format!("{:?} {}", IfName::new("vcan0"), IfName::from("vcan0")), "\"vcan0\" vcan0");
    }
}
