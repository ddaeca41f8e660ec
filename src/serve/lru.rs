//! A small bounded least-recently-used map (the map store and the map-encoding cache hold tens to a few
//! thousand entries, so a linear scan for the oldest entry on eviction costs less than it saves),
//! bounded by its number of entries and, for entries inserted with their size, by their bytes.

use std::collections::HashMap;
use std::hash::Hash;

/// At most `capacity` entries of at most `max_bytes` together; inserting into a full map evicts the
/// least recently used entries until the new one fits.
#[derive(Debug)]
pub struct Lru<K, V> {
    capacity: usize,
    max_bytes: usize,
    bytes: usize,
    clock: u64,
    /// `(last use, size in bytes, value)`.
    entries: HashMap<K, (u64, usize, V)>,
}

impl<K: Eq + Hash + Clone, V> Lru<K, V> {
    /// A capacity of 0 keeps nothing.
    pub fn new(capacity: usize) -> Self {
        Self::with_max_bytes(capacity, usize::MAX)
    }

    /// Bounded in bytes too (sizes as given to [`Lru::insert_sized`]).
    pub fn with_max_bytes(capacity: usize, max_bytes: usize) -> Self {
        Lru {
            capacity,
            max_bytes,
            bytes: 0,
            clock: 0,
            entries: HashMap::new(),
        }
    }

    fn tick(&mut self) -> u64 {
        self.clock += 1;
        self.clock
    }

    /// The value of `key`, marking it most recently used.
    pub fn get(&mut self, key: &K) -> Option<&V> {
        let now = self.tick();
        let entry = self.entries.get_mut(key)?;
        entry.0 = now;
        Some(&entry.2)
    }

    pub fn contains(&self, key: &K) -> bool {
        self.entries.contains_key(key)
    }

    /// Inserts or replaces `key` (counted as 0 bytes), evicting the least recently used entry when
    /// full.
    pub fn insert(&mut self, key: K, value: V) {
        self.insert_sized(key, value, 0);
    }

    /// Inserts or replaces `key`, which holds `bytes`, evicting least recently used entries until it
    /// fits. Returns false (and keeps nothing new) when it cannot fit even alone.
    pub fn insert_sized(&mut self, key: K, value: V, bytes: usize) -> bool {
        if self.capacity == 0 || bytes > self.max_bytes {
            return false;
        }
        let now = self.tick();
        if let Some((_, old, _)) = self.entries.remove(&key) {
            self.bytes -= old;
        }
        while self.entries.len() >= self.capacity || self.bytes + bytes > self.max_bytes {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, (used, _, _))| *used)
                .map(|(k, _)| k.clone());
            let Some(oldest) = oldest else { break };
            if let Some((_, size, _)) = self.entries.remove(&oldest) {
                self.bytes -= size;
            }
        }
        self.bytes += bytes;
        self.entries.insert(key, (now, bytes, value));
        true
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// The sizes of the entries held, as given on insertion.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evicts_the_least_recently_used_entry() {
        let mut lru = Lru::new(2);
        lru.insert("a", 1);
        lru.insert("b", 2);
        assert_eq!(lru.get(&"a"), Some(&1)); // a is now newer than b
        lru.insert("c", 3);
        assert!(lru.contains(&"a"));
        assert!(!lru.contains(&"b"));
        assert!(lru.contains(&"c"));
        assert_eq!(lru.len(), 2);
        lru.insert("a", 10); // replacing does not evict
        assert_eq!(lru.len(), 2);
        assert_eq!(lru.get(&"a"), Some(&10));
        assert!(lru.contains(&"c"));
    }

    #[test]
    fn evicts_by_bytes_and_refuses_what_cannot_fit() {
        let mut lru = Lru::with_max_bytes(10, 100);
        assert!(lru.insert_sized("a", 1, 40));
        assert!(lru.insert_sized("b", 2, 40));
        assert_eq!(lru.get(&"a"), Some(&1)); // b is now the oldest
        assert!(lru.insert_sized("c", 3, 50)); // 130 > 100: b goes
        assert!(!lru.contains(&"b"));
        assert_eq!((lru.len(), lru.bytes()), (2, 90));
        assert!(lru.insert_sized("c", 30, 20)); // replacing frees the old size first
        assert_eq!((lru.len(), lru.bytes()), (2, 60));
        assert!(!lru.insert_sized("huge", 4, 101));
        assert_eq!(
            (lru.len(), lru.bytes()),
            (2, 60),
            "a refused entry evicts nothing"
        );
        assert!(lru.insert_sized("d", 5, 100)); // fits alone: everything else goes
        assert_eq!((lru.len(), lru.bytes()), (1, 100));
        assert_eq!(lru.get(&"d"), Some(&5));
    }

    #[test]
    fn zero_capacity_keeps_nothing() {
        let mut lru = Lru::new(0);
        lru.insert(1, 1);
        assert!(lru.is_empty());
        assert_eq!(lru.get(&1), None);
    }
}
