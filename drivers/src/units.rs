//! Drive-native units.
