//! CiA 301: NMT, SYNC, heartbeat, EMCY, expedited SDO.
