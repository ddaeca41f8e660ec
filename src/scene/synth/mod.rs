//! The synthetic driving world (in progress).
