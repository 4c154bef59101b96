//! A small most-recently-used cache of per-layout GPU state (pair indices, loss offsets and
//! scales), keyed by a batch's CSR offsets: building an index means host tables and uploads,
//! and a training run cycles through only a handful of layouts (n = 2..8 at a fixed B).
use crate::batch::BatchLayout;
use crate::error::Result;
use std::collections::VecDeque;
use std::sync::Arc;

/// Entries kept by [`LayoutCache::default`]: every uniform layout of n = 2..8 for a training
/// batch size and an evaluation batch size, with room to spare.
pub const DEFAULT_CAPACITY: usize = 16;

/// Per-layout values of type `T`, the most recently used first.
pub struct LayoutCache<T> {
    entries: VecDeque<(Vec<usize>, Arc<T>)>,
    capacity: usize,
}

impl<T> Default for LayoutCache<T> {
    fn default() -> Self {
        LayoutCache::new(DEFAULT_CAPACITY)
    }
}

impl<T> std::fmt::Debug for LayoutCache<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LayoutCache")
            .field("entries", &self.entries.len())
            .field("capacity", &self.capacity)
            .finish()
    }
}

impl<T> LayoutCache<T> {
    /// An empty cache holding at most `capacity` layouts (at least one).
    pub fn new(capacity: usize) -> Self {
        LayoutCache { entries: VecDeque::new(), capacity: capacity.max(1) }
    }

    /// The entry of `layout`, built by `build` on a miss; the least recently used entry is
    /// dropped when the cache is full. A failed build leaves the cache unchanged.
    pub fn get_or_build(
        &mut self,
        layout: &BatchLayout,
        build: impl FnOnce(&BatchLayout) -> Result<T>,
    ) -> Result<Arc<T>> {
        if let Some(pos) = self.entries.iter().position(|(offs, _)| offs.as_slice() == layout.offsets()) {
            if let Some(hit) = self.entries.remove(pos) {
                let value = hit.1.clone();
                self.entries.push_front(hit);
                return Ok(value);
            }
        }
        let value = Arc::new(build(layout)?);
        self.entries.push_front((layout.offsets().to_vec(), value.clone()));
        self.entries.truncate(self.capacity);
        Ok(value)
    }

    /// Layouts currently held.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hits_reuse_and_the_least_recent_entry_goes() {
        let mut c: LayoutCache<usize> = LayoutCache::new(2);
        let (a, b, d) = (
            BatchLayout::uniform(2, 3).unwrap(),
            BatchLayout::uniform(2, 4).unwrap(),
            BatchLayout::uniform(3, 3).unwrap(),
        );
        let mut builds = 0;
        let get = |c: &mut LayoutCache<usize>, l: &BatchLayout, builds: &mut usize| {
            *c.get_or_build(l, |l| {
                *builds += 1;
                Ok(l.num_cameras())
            })
            .unwrap()
        };
        assert_eq!(get(&mut c, &a, &mut builds), 6);
        assert_eq!(get(&mut c, &b, &mut builds), 8);
        assert_eq!(get(&mut c, &a, &mut builds), 6);
        assert_eq!(builds, 2, "a hit must not rebuild");
        // a is the most recent: d evicts b.
        assert_eq!(get(&mut c, &d, &mut builds), 9);
        assert_eq!(c.len(), 2);
        assert_eq!(get(&mut c, &a, &mut builds), 6);
        assert_eq!(builds, 3);
        assert_eq!(get(&mut c, &b, &mut builds), 8);
        assert_eq!(builds, 4, "b was evicted");
        let err = c.get_or_build(&BatchLayout::uniform(1, 2).unwrap(), |_| {
            Err(crate::Error::InvalidInput("no".into()))
        });
        assert!(err.is_err());
        assert_eq!(c.len(), 2);
    }
}
