//! The per-frame path allocates nothing: a counting global allocator watches the updates.

use cel_memory::synthetic::{generate, SceneConfig};
use cel_memory::{MemoryConfig, SequentialMemory};
use shared_types::{FusedState, Message};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the counter is a const-initialised thread local,
// which needs no allocation.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

#[test]
fn an_update_allocates_nothing_in_either_mode_even_on_resets_and_gaps() {
    let mut frames = generate(&SceneConfig {
        frames: 120,
        ..SceneConfig::interference(12)
    });
    // Bad input on the way: a gap, a backward frame id, a new episode, a bad camera.
    frames.remove(40);
    frames[60].map.header.frame_id = 3;
    for f in frames.iter_mut().skip(80) {
        f.map.header.episode = 1;
    }
    frames[100].map.camera.fx = -1.0;
    for passthrough in [false, true] {
        let cfg = MemoryConfig {
            passthrough,
            ..MemoryConfig::default()
        };
        let mut mem = Box::new(SequentialMemory::new(cfg).expect("valid config"));
        let mut out = Box::new(FusedState::zeroed());
        let before = allocations();
        let mut errors = 0;
        for f in &frames {
            if mem.update(&f.map, &mut out).is_err() {
                errors += 1;
            }
        }
        let after = allocations();
        assert_eq!(
            after - before,
            0,
            "allocations during {} updates",
            frames.len()
        );
        assert!(mem.stats().updates as usize == frames.len());
        assert!(passthrough || errors == 1);
        assert!(mem.stats().resets >= 2 && mem.stats().gaps >= 1);
    }
}
