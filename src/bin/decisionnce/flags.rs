//! Value parsers for numeric flags, so a value out of range is refused with the flag's name
//! before any work starts.

/// A count or size that must be at least 1.
pub fn at_least_one(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("expected a whole number of at least 1, got '{s}'")),
    }
}

/// A frame count that must be at least 2 (a change needs two frames).
pub fn at_least_two(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if n >= 2 => Ok(n),
        Ok(n) => Err(format!("must be at least 2, got {n}")),
        Err(_) => Err(format!("expected a whole number of at least 2, got '{s}'")),
    }
}

#[cfg(test)]
mod tests {
    use super::{at_least_one, at_least_two};

    #[test]
    fn counts_start_at_one() {
        assert_eq!(at_least_one("3"), Ok(3));
        assert!(at_least_one("0").unwrap_err().contains("at least 1"));
        assert!(at_least_one("-2").unwrap_err().contains("'-2'"));
        assert!(at_least_one("1.5").is_err());
        assert_eq!(at_least_two("2"), Ok(2));
        assert!(at_least_two("1").unwrap_err().contains("at least 2"));
        assert!(at_least_two("x").is_err());
    }
}
