//! The recorder's write path allocates nothing per sample: 10,000 records pushed through a
//! topic's writer (several full-buffer writes to the file among them) and the file closed, counted by the counting
//! global allocator.

#[path = "common/alloc_count.rs"]
mod alloc_count;

use obsloop::runtime::msg::{ControlMsg, Values};
use obsloop::runtime::record::{FileHeader, Writer};

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

#[test]
fn pushing_records_allocates_nothing() {
    let dir = std::env::temp_dir().join(format!("obsloop-record-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("control.bin");
    let mut w = Writer::<ControlMsg>::create(&path, &FileHeader::of::<ControlMsg>(7, 1_000_000));
    let mut c = ControlMsg {
        u: Values::from_slice(&[1.0, -2.0]).unwrap(),
        ..ControlMsg::default()
    };
    let allocs = alloc_count::allocations_during(|| {
        for k in 0..10_000u64 {
            c.h.seq = k;
            w.push(k, &c);
        }
        w.close();
    });
    assert_eq!((w.written, w.error.as_deref()), (10_000, None));
    let len = std::fs::metadata(&path).unwrap().len() as usize;
    assert_eq!(
        len,
        obsloop::runtime::record::HEADER_LEN + 10_000 * (8 + size_of::<ControlMsg>())
    );
    assert_eq!(allocs, 0, "allocations in 10,000 recorded samples");
    let _ = std::fs::remove_dir_all(&dir);
}
