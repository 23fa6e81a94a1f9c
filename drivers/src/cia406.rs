//! CiA 406 encoder profile.
