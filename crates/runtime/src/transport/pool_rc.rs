//! An iceoryx2 service type that loans samples without touching the global allocator.
//!
//! iceoryx2 0.10's `ipc::Service` uses an `Rc` as its `ArcThreadSafetyPolicy`, and every
//! `Publisher::loan_uninit` wraps the loaned chunk's bookkeeping in a fresh one
//! (`SampleMutUninit::new` → `ChunkMutSharedState::new`): one `malloc` and one `free` per
//! message, on every hop of the control loop. Upstream tracks this as eclipse-iceoryx/iceoryx2
//! issue #101 ("Introduce Rc with custom allocator"). Until that lands, [`Ipc`] is
//! `ipc::Service` with the `Rc` swapped for [`PoolRc`], whose blocks come from a per-thread free
//! list: after the first few loans have filled it, a loan pops a block and the sample's last
//! drop pushes it back.
//!
//! Only the process-local reference counting differs; every shared-memory and file-system
//! building block is `ipc::Service`'s, so processes (and nodes) of both types meet on the same
//! services.

use core::alloc::Layout;
use core::cell::Cell;
use core::fmt::{self, Debug};
use core::marker::PhantomData;
use core::ops::Deref;
use core::ptr::{self, NonNull};
use std::alloc::{alloc, dealloc};

use iceoryx2::service::internal::ServiceInternal;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::arc_sync_policy::{ArcSyncPolicy, ArcSyncPolicyCreationError, LockGuard};
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::{
    bag, dynamic_storage, event, hash, monitoring, reactor, resizable_shared_memory, serialize,
    shared_memory, static_storage, zero_copy_connection,
};

/// Size classes are multiples of this; it is also every pooled block's alignment, so any type
/// aligned to at most this can reuse any block of its class.
const GRANULE: usize = 16;
/// Largest pooled block. iceoryx2's per-sample state is a few dozen bytes; bigger values are
/// not made per message, so pooling them would only keep idle memory around.
const MAX_POOLED: usize = 1024;
const CLASSES: usize = MAX_POOLED / GRANULE;

thread_local! {
    // Heads of the intrusive free lists, one per size class (null = empty). `Cell` of a raw
    // pointer has no destructor, so no TLS destructor is registered: the key stays usable while
    // other thread-locals are torn down (a sample dropped from one still finds its list), and a
    // thread that exits leaks its idle blocks rather than paying for a teardown hook.
    static FREE: [Cell<*mut u8>; CLASSES] = const { [const { Cell::new(ptr::null_mut()) }; CLASSES] };
}

/// The free-list index and block layout `layout` is served from, or `None` to go straight to
/// the global allocator.
const fn class_of(layout: Layout) -> Option<(usize, Layout)> {
    if layout.align() > GRANULE || layout.size() > MAX_POOLED || layout.size() == 0 {
        return None;
    }
    let granules = layout.size().div_ceil(GRANULE);
    match Layout::from_size_align(granules * GRANULE, GRANULE) {
        Ok(block) => Some((granules - 1, block)),
        Err(_) => None,
    }
}

/// A block for `layout` (recycled if its class has one), or null if the allocator failed.
#[inline]
fn take_block(layout: Layout) -> *mut u8 {
    let Some((class, block)) = class_of(layout) else {
        // SAFETY: `Inner<T>` holds a `usize`, so `layout` is never zero-sized.
        return unsafe { alloc(layout) };
    };
    let recycled = FREE
        .try_with(|free| {
            let head = free[class].get();
            if !head.is_null() {
                // SAFETY: every pointer on a list is a live `block`-layout allocation whose first
                // word `give_block` set to the next list entry (a `*mut u8`, so provenance is
                // kept), and nothing else references a block while it is listed.
                free[class].set(unsafe { head.cast::<*mut u8>().read() });
            }
            head
        })
        .unwrap_or(ptr::null_mut());
    if recycled.is_null() {
        // SAFETY: `block` has a non-zero size.
        unsafe { alloc(block) }
    } else {
        recycled
    }
}

/// Hands back a block `take_block(layout)` returned, whose contents are already dropped.
///
/// # Safety
/// `block` came from `take_block` with this same `layout` and is not used again by the caller.
#[inline]
unsafe fn give_block(block: *mut u8, layout: Layout) {
    let Some((class, block_layout)) = class_of(layout) else {
        // SAFETY: unpooled blocks were allocated with exactly `layout`.
        unsafe { dealloc(block, layout) };
        return;
    };
    let listed = FREE.try_with(|free| {
        // SAFETY: the block is at least `GRANULE` bytes, `GRANULE`-aligned and ours, so its first
        // word can hold the link.
        unsafe { block.cast::<*mut u8>().write(free[class].get()) };
        free[class].set(block);
    });
    if listed.is_err() {
        // SAFETY: pooled blocks are allocated with `block_layout`, whichever thread takes them.
        unsafe { dealloc(block, block_layout) };
    }
}

struct Inner<T> {
    refs: Cell<usize>,
    value: T,
}

/// A single-threaded reference-counted pointer like `Rc<T>`, without weak references, whose
/// memory is recycled through a per-thread free list (see the [module docs](self)).
///
/// Blocks are never returned to the system: freeing one would put the allocator back on the
/// loop's path, and nothing is gained by it, as the pool holds at most as many blocks per size
/// class as were ever live at once on the thread, which for iceoryx2 is bounded by the ports'
/// loan and borrow limits. A `PoolRc` dropped on another thread than the one that created it (iceoryx2
/// never does this, the type is neither `Send` nor `Sync`) would merely move its block to that
/// thread's list: blocks of a class all have the same layout, whichever thread made them.
pub struct PoolRc<T> {
    ptr: NonNull<Inner<T>>,
    // Owns an `Inner<T>` for drop check; the raw pointer already makes this `!Send` and `!Sync`,
    // as the counter is not atomic.
    _owns: PhantomData<Inner<T>>,
}

impl<T> PoolRc<T> {
    /// Moves `value` into a (recycled if possible) block; `None` if the allocator is exhausted.
    pub fn try_new(value: T) -> Option<Self> {
        let layout = Layout::new::<Inner<T>>();
        let ptr = NonNull::new(take_block(layout).cast::<Inner<T>>())?;
        // SAFETY: the block is fresh or recycled (its last value dropped), fits `layout`, and is
        // aligned for it (`class_of` only pools alignments up to `GRANULE`).
        unsafe {
            ptr.as_ptr().write(Inner {
                refs: Cell::new(1),
                value,
            })
        };
        Some(Self {
            ptr,
            _owns: PhantomData,
        })
    }

    fn inner(&self) -> &Inner<T> {
        // SAFETY: the block holds a live `Inner<T>` while any `PoolRc` to it exists, and the
        // only `&mut` to it (`abandon_in_place`) requires the count to be 1, i.e. no other.
        unsafe { self.ptr.as_ref() }
    }

    /// How many `PoolRc`s share this value.
    pub fn ref_count(this: &Self) -> usize {
        this.inner().refs.get()
    }

    /// Whether both point to the same value.
    pub fn ptr_eq(a: &Self, b: &Self) -> bool {
        a.ptr == b.ptr
    }

    /// The block's address, to see where values land.
    pub fn as_ptr(this: &Self) -> *const T {
        // SAFETY: in bounds of the live block; no reference is created.
        unsafe { &raw const (*this.ptr.as_ptr()).value }
    }
}

impl<T> Deref for PoolRc<T> {
    type Target = T;

    fn deref(&self) -> &T {
        &self.inner().value
    }
}

impl<T> Clone for PoolRc<T> {
    #[inline]
    fn clone(&self) -> Self {
        let refs = &self.inner().refs;
        // Like `Rc`: an overflowing count would later free a live value, and only leaked clones
        // can get there, so stop the process rather than risk it.
        if refs.get() == usize::MAX {
            std::process::abort();
        }
        refs.set(refs.get() + 1);
        Self {
            ptr: self.ptr,
            _owns: PhantomData,
        }
    }
}

impl<T> Drop for PoolRc<T> {
    #[inline]
    fn drop(&mut self) {
        let refs = &self.inner().refs;
        let left = refs.get() - 1;
        refs.set(left);
        if left == 0 {
            // SAFETY: this was the last `PoolRc`, so nothing else can reach the value; it is
            // dropped once, then its block (no longer read) goes back to the pool it came from.
            // A panicking `T::drop` leaks the block, as `Rc` does.
            unsafe {
                ptr::drop_in_place(&raw mut (*self.ptr.as_ptr()).value);
                give_block(self.ptr.as_ptr().cast(), Layout::new::<Inner<T>>());
            }
        }
    }
}

impl<T: Debug> Debug for PoolRc<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Same shape as `SingleThreaded`'s derived output (`Rc` prints its value).
        f.debug_struct("PoolRc")
            .field("data", &self.inner().value)
            .finish()
    }
}

impl<T: Abandonable> Abandonable for PoolRc<T> {
    /// As `SingleThreaded`: the sole owner abandons the value in place and its block is leaked
    /// with it (the abandoned value must never be dropped, and iceoryx2's abandon paths are for
    /// crash tests, not the loop); a shared one just gives up its reference.
    unsafe fn abandon_in_place(mut this: NonNull<Self>) {
        // SAFETY: the caller passes a valid, not yet dropped `PoolRc` it will not use again.
        let this = unsafe { this.as_mut() };
        if Self::ref_count(this) == 1 {
            // SAFETY: the count is 1, so this is the only path to the value (as `Rc::get_mut`).
            let value = unsafe { &mut (*this.ptr.as_ptr()).value };
            // SAFETY: `value` is live and, like the block, never touched again.
            unsafe { T::abandon_in_place(NonNull::from_mut(value)) };
        } else {
            // SAFETY: `this` is valid and, per the contract, forgotten by the caller afterwards.
            unsafe { ptr::drop_in_place(this) };
        }
    }
}

/// Access to a [`PoolRc`]'s value for as long as the `PoolRc` it was locked from is borrowed.
/// `SingleThreaded`'s guard holds an extra `Rc` clone; borrowing gives the same guarantees (the
/// borrowed pointer keeps the count ≥ 1) without touching the counter.
pub struct Guard<'parent, T> {
    value: &'parent T,
}

impl<T> Deref for Guard<'_, T> {
    type Target = T;

    fn deref(&self) -> &T {
        self.value
    }
}

impl<'parent, T: Send + Debug + Abandonable> LockGuard<'parent, T> for Guard<'parent, T> {}

impl<T: Send + Debug + Abandonable> ArcSyncPolicy<T> for PoolRc<T> {
    type LockGuard<'parent>
        = Guard<'parent, T>
    where
        Self: 'parent,
        T: 'parent;

    #[inline]
    fn new(value: T) -> Result<Self, ArcSyncPolicyCreationError> {
        Self::try_new(value).ok_or(ArcSyncPolicyCreationError::InsufficientResources)
    }

    #[inline]
    fn lock(&self) -> Self::LockGuard<'_> {
        Guard { value: self }
    }
}

/// `iceoryx2::service::ipc::Service` (0.10.0, `src/service/ipc.rs`) with [`PoolRc`] as the
/// thread-safety policy; every other building block is copied verbatim so the two interoperate.
#[derive(Debug, Clone)]
pub struct Ipc {}

impl iceoryx2::service::Service for Ipc {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::recommended::Ipc;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = PoolRc<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl ServiceInternal<Ipc> for Ipc {}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering::Relaxed};

    use super::*;

    /// Counts its drops in a shared cell.
    #[derive(Debug)]
    struct Tracked<'a, const PAD: usize> {
        drops: &'a Cell<u32>,
        _pad: [u8; PAD],
    }

    impl<'a, const PAD: usize> Tracked<'a, PAD> {
        fn new(drops: &'a Cell<u32>) -> Self {
            Self {
                drops,
                _pad: [0; PAD],
            }
        }
    }

    impl<const PAD: usize> Drop for Tracked<'_, PAD> {
        fn drop(&mut self) {
            self.drops.set(self.drops.get() + 1);
        }
    }

    /// A policy payload that records whether it was abandoned or dropped.
    #[derive(Debug)]
    struct Resource {
        abandoned: Arc<AtomicBool>,
        dropped: Arc<AtomicBool>,
    }

    impl Drop for Resource {
        fn drop(&mut self) {
            self.dropped.store(true, Relaxed);
        }
    }

    impl Abandonable for Resource {
        unsafe fn abandon_in_place(this: NonNull<Self>) {
            // SAFETY: the caller passes a valid `Resource`.
            let this = unsafe { this.as_ref() };
            this.abandoned.store(true, Relaxed);
        }
    }

    #[repr(align(32))]
    struct Aligned32(#[allow(dead_code)] [u8; 32]);

    #[test]
    fn clones_share_and_the_value_drops_exactly_once() {
        let drops = Cell::new(0);
        let a = PoolRc::try_new(Tracked::<8>::new(&drops)).unwrap();
        let b = a.clone();
        let c = b.clone();
        assert!(PoolRc::ptr_eq(&a, &c));
        assert_eq!(PoolRc::ref_count(&a), 3);
        drop(a);
        drop(c);
        assert_eq!(drops.get(), 0, "dropped while a reference remained");
        assert_eq!(PoolRc::ref_count(&b), 1);
        drop(b);
        assert_eq!(drops.get(), 1);
    }

    #[test]
    fn a_freed_block_is_reused_by_the_same_size_class() {
        let drops = Cell::new(0);
        let first = PoolRc::try_new(Tracked::<24>::new(&drops)).unwrap();
        let addr = PoolRc::as_ptr(&first).cast::<u8>();
        drop(first);
        // A different type of the same class (8 + 8 + 24 = 40 → 48 bytes) takes the block.
        let second = PoolRc::try_new([7u64; 4]).unwrap();
        assert_eq!(PoolRc::as_ptr(&second).cast::<u8>(), addr);
        assert_eq!(*second, [7; 4]);
        // While it is taken, the next value of the class needs another block.
        let third = PoolRc::try_new([1u64; 4]).unwrap();
        assert_ne!(PoolRc::as_ptr(&third).cast::<u8>(), addr);
        // Last in, first out: dropping both hands out `second`'s block first.
        drop(third);
        drop(second);
        let fourth = PoolRc::try_new([2u64; 4]).unwrap();
        assert_eq!(PoolRc::as_ptr(&fourth).cast::<u8>(), addr);
        assert_eq!(drops.get(), 1);
    }

    #[test]
    fn other_size_classes_do_not_take_the_block() {
        let small = PoolRc::try_new(1u64).unwrap();
        let addr = PoolRc::as_ptr(&small).cast::<u8>();
        drop(small);
        let bigger = PoolRc::try_new([0u64; 16]).unwrap();
        assert_ne!(PoolRc::as_ptr(&bigger).cast::<u8>(), addr);
        let same = PoolRc::try_new(2u32).unwrap();
        assert_eq!(PoolRc::as_ptr(&same).cast::<u8>(), addr);
    }

    #[test]
    fn large_and_overaligned_values_use_the_allocator_directly() {
        assert_eq!(class_of(Layout::new::<Inner<[u8; 2048]>>()), None);
        assert_eq!(class_of(Layout::new::<Inner<Aligned32>>()), None);
        assert_eq!(
            class_of(Layout::new::<Inner<u8>>()).map(|(c, l)| (c, l.size(), l.align())),
            Some((0, 16, 16))
        );
        assert_eq!(
            class_of(Layout::from_size_align(MAX_POOLED, 8).unwrap()).map(|(c, _)| c),
            Some(CLASSES - 1)
        );

        let drops = Cell::new(0);
        let big = PoolRc::try_new(Tracked::<4096>::new(&drops)).unwrap();
        let big2 = big.clone();
        drop(big);
        assert_eq!(drops.get(), 0);
        drop(big2);
        assert_eq!(drops.get(), 1);

        for _ in 0..3 {
            let a = PoolRc::try_new(Aligned32([5; 32])).unwrap();
            assert_eq!(PoolRc::as_ptr(&a) as usize % 32, 0);
            assert_eq!(a.0, [5; 32]);
        }
    }

    #[test]
    fn nested_values_recycle_their_blocks_while_dropping() {
        let drops = Cell::new(0);
        let inner = PoolRc::try_new(Tracked::<0>::new(&drops)).unwrap();
        let inner_addr = PoolRc::as_ptr(&inner).cast::<u8>();
        let outer = PoolRc::try_new(inner).unwrap();
        let outer_addr = PoolRc::as_ptr(&outer).cast::<u8>();
        // Both are 16-byte-class blocks: the inner one goes back while the outer is dropping.
        drop(outer);
        assert_eq!(drops.get(), 1);
        let first = PoolRc::try_new(Tracked::<0>::new(&drops)).unwrap();
        let second = PoolRc::try_new(Tracked::<0>::new(&drops)).unwrap();
        assert_eq!(PoolRc::as_ptr(&first).cast::<u8>(), outer_addr);
        assert_eq!(PoolRc::as_ptr(&second).cast::<u8>(), inner_addr);
        drop((first, second));
        assert_eq!(drops.get(), 3);
    }

    #[test]
    fn the_policy_locks_clones_and_abandons_like_single_threaded() {
        let abandoned = Arc::new(AtomicBool::new(false));
        let dropped = Arc::new(AtomicBool::new(false));
        let policy = <PoolRc<Resource> as ArcSyncPolicy<Resource>>::new(Resource {
            abandoned: abandoned.clone(),
            dropped: dropped.clone(),
        })
        .unwrap();
        assert!(!policy.lock().abandoned.load(Relaxed));
        assert!(format!("{policy:?}").starts_with("PoolRc { data: Resource"));

        // A shared reference is only released.
        let shared = policy.clone();
        shared.abandon();
        assert!(!abandoned.load(Relaxed) && !dropped.load(Relaxed));
        assert_eq!(PoolRc::ref_count(&policy), 1);

        // The sole owner abandons the value in place and never drops it.
        policy.abandon();
        assert!(abandoned.load(Relaxed));
        assert!(!dropped.load(Relaxed));
    }
}
