//! A fixed-capacity ring: the last `capacity` values pushed, the oldest overwritten by the
//! next push once it is full. The slots are allocated once, at construction; a push writes
//! into a slot and never allocates. The stages keep their windows in it: the memory's
//! history of the last steps, the cognition's target sightings and breadcrumbs, the ACM's
//! window of candidates and the policy's recent rewards.

/// The last `capacity()` values pushed, oldest to newest.
#[derive(Debug, Clone, PartialEq)]
pub struct Ring<T> {
    slots: Box<[T]>,
    /// The slot the next push writes.
    next: usize,
    len: usize,
}

impl<T: Clone> Ring<T> {
    /// An empty ring of `capacity` slots (at least one), each holding a copy of `fill` until
    /// a push overwrites it (the filler is never read back).
    pub fn new(capacity: usize, fill: T) -> Self {
        Ring {
            slots: vec![fill; capacity.max(1)].into_boxed_slice(),
            next: 0,
            len: 0,
        }
    }
}

impl<T: Clone + Default> Ring<T> {
    /// An empty ring of `capacity` slots (at least one), filled with `T::default()`.
    pub fn with_capacity(capacity: usize) -> Self {
        Ring::new(capacity, T::default())
    }
}

impl<T> Ring<T> {
    /// How many values the ring holds when full.
    pub fn capacity(&self) -> usize {
        self.slots.len()
    }

    /// How many values it holds now.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The next push overwrites the oldest value.
    pub fn is_full(&self) -> bool {
        self.len == self.slots.len()
    }

    /// Forgets every value (the slots stay allocated).
    pub fn clear(&mut self) {
        self.len = 0;
        self.next = 0;
    }

    /// Appends `value` as the newest; when the ring is full, the oldest value makes room and
    /// is returned.
    pub fn push(&mut self, value: T) -> Option<T> {
        let cap = self.slots.len();
        let old = std::mem::replace(&mut self.slots[self.next], value);
        self.next = (self.next + 1) % cap;
        if self.len == cap {
            Some(old)
        } else {
            self.len += 1;
            None
        }
    }

    /// Slot of the value `k` places before the newest (`k < len`).
    fn slot_back(&self, k: usize) -> usize {
        let cap = self.slots.len();
        (self.next + cap - 1 - k) % cap
    }

    /// The value `k` pushes before the newest: `get(0)` is the newest, `get(len - 1)` the
    /// oldest; `None` for `k >= len`.
    pub fn get(&self, k: usize) -> Option<&T> {
        (k < self.len).then(|| &self.slots[self.slot_back(k)])
    }

    /// The newest value.
    pub fn newest(&self) -> Option<&T> {
        self.get(0)
    }

    /// The oldest value.
    pub fn oldest(&self) -> Option<&T> {
        self.len.checked_sub(1).and_then(|k| self.get(k))
    }

    /// The values oldest first (`.rev()` for newest first).
    pub fn iter(&self) -> impl DoubleEndedIterator<Item = &T> + ExactSizeIterator + '_ {
        (0..self.len)
            .rev()
            .map(move |k| &self.slots[self.slot_back(k)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collect(r: &Ring<u32>) -> Vec<u32> {
        r.iter().copied().collect()
    }

    #[test]
    fn a_ring_keeps_the_last_capacity_values_oldest_first() {
        let mut r = Ring::with_capacity(3);
        assert!(r.is_empty() && r.newest().is_none() && r.oldest().is_none());
        for v in 1..=2 {
            r.push(v);
        }
        assert_eq!(collect(&r), [1, 2]);
        assert!(!r.is_full());
        for v in 3..=7 {
            r.push(v);
        }
        assert_eq!(collect(&r), [5, 6, 7]);
        assert!(r.is_full());
        assert_eq!((r.len(), r.capacity()), (3, 3));
        assert_eq!(r.iter().rev().copied().collect::<Vec<_>>(), [7, 6, 5]);
    }

    #[test]
    fn get_counts_back_from_the_newest() {
        let mut r = Ring::with_capacity(4);
        for v in 10..16u32 {
            r.push(v);
        }
        assert_eq!(r.get(0), Some(&15));
        assert_eq!(r.get(3), Some(&12));
        assert_eq!(r.get(4), None);
        assert_eq!(r.newest(), Some(&15));
        assert_eq!(r.oldest(), Some(&12));
    }

    #[test]
    fn a_push_into_a_full_ring_returns_the_value_it_evicts() {
        let mut r = Ring::with_capacity(2);
        assert_eq!(r.push(1u32), None);
        assert_eq!(r.push(2), None);
        assert_eq!(r.push(3), Some(1));
        assert_eq!(r.push(4), Some(2));
        assert_eq!(collect(&r), [3, 4]);
    }

    #[test]
    fn clear_empties_the_ring_and_it_fills_again_from_the_start() {
        let mut r = Ring::with_capacity(3);
        for v in 0..5u32 {
            r.push(v);
        }
        r.clear();
        assert!(r.is_empty() && r.get(0).is_none() && r.iter().next().is_none());
        // Values from before the clear are never read back nor returned as evicted.
        assert_eq!(r.push(9), None);
        assert_eq!(r.push(8), None);
        assert_eq!(collect(&r), [9, 8]);
        assert_eq!(r.capacity(), 3);
    }

    #[test]
    fn a_ring_of_capacity_zero_holds_one_value() {
        let mut r = Ring::new(0, 0u32);
        assert_eq!(r.capacity(), 1);
        assert_eq!(r.push(1), None);
        assert_eq!(r.push(2), Some(1));
        assert_eq!(collect(&r), [2]);
    }

    #[test]
    fn the_iterator_knows_its_length() {
        let mut r = Ring::with_capacity(5);
        for v in 0..7u32 {
            r.push(v);
        }
        let it = r.iter();
        assert_eq!(it.len(), 5);
        assert_eq!(r.iter().rev().nth(1), Some(&5));
    }
}
