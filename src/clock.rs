//! The wall clock as the project stamps it: nanoseconds since the Unix epoch.

/// Nanoseconds since the Unix epoch, now; 0 for a clock set before 1970.
pub fn wall_clock_nanos() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}
