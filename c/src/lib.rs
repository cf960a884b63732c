//! A C ABI for an outside loop stage (`include/obsloop_port.h`): the runtime's own topic opening
//! and the contract's payload types behind five functions, so a C stage needs no iceoryx2 C
//! binding (iceoryx2 0.10's builds from its source tree with CMake and is not on crates.io).
//! The stage fills the header and bumps the wake counter itself, from the generated contract
//! header (`obsloop schema --c`), as any outside process does.

use std::ffi::{CStr, c_char, c_int};

use iceoryx2::prelude::Node;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use obsloop_runtime::Ipc;
use obsloop_runtime::message::Message;
use obsloop_runtime::msg::{ControlMsg, EstimateMsg, MeasurementMsg, StateMsg};
use obsloop_runtime::ports::{self, open_topic};
use obsloop_runtime::topics::Topic;

/// One loop topic's service, typed by its payload.
enum Service {
    State(PortFactory<Ipc, StateMsg, ()>),
    Measurement(PortFactory<Ipc, MeasurementMsg, ()>),
    Estimate(PortFactory<Ipc, EstimateMsg, ()>),
    Control(PortFactory<Ipc, ControlMsg, ()>),
}

/// The stage's output, through the runtime's own port. The stage bumps the wake counter
/// itself (the contract's rule for every outside publisher), so the port does not.
enum Output {
    State(ports::Output<StateMsg>),
    Measurement(ports::Output<MeasurementMsg>),
    Estimate(ports::Output<EstimateMsg>),
    Control(ports::Output<ControlMsg>),
}

/// The stage's input, through the runtime's own port.
enum Input {
    State(ports::Input<StateMsg>),
    Measurement(ports::Input<MeasurementMsg>),
    Estimate(ports::Input<EstimateMsg>),
    Control(ports::Input<ControlMsg>),
}

/// The stage behind an `obsloop_stage *`. Field order is drop order: ports, services, node.
pub struct Stage {
    output: Output,
    input: Option<Input>,
    services: Vec<Service>,
    _node: Node<Ipc>,
}

/// One line to stderr, and the error return.
fn fail(what: &str, e: impl std::fmt::Display) -> c_int {
    eprintln!("obsloop-c: {what}: {e}");
    -1
}

fn topic(i: c_int) -> Result<Topic, String> {
    usize::try_from(i)
        .ok()
        .and_then(|i| Topic::LOOP.get(i).copied())
        .ok_or_else(|| format!("topic {i}: not 0..=3 (OBSLOOP_TOPIC_*)"))
}

fn service(node: &Node<Ipc>, run_id: &str, t: Topic) -> Result<Service, String> {
    let e = |e: obsloop_runtime::topics::TransportError| e.to_string();
    Ok(match t {
        Topic::State => Service::State(open_topic(node, run_id, t).map_err(e)?),
        Topic::Measurement => Service::Measurement(open_topic(node, run_id, t).map_err(e)?),
        Topic::Estimate => Service::Estimate(open_topic(node, run_id, t).map_err(e)?),
        _ => Service::Control(open_topic(node, run_id, t).map_err(e)?),
    })
}

fn output(s: &Service, run_id: &str, t: Topic) -> Result<Output, String> {
    fn port<M: Message>(
        f: &PortFactory<Ipc, M, ()>,
        run_id: &str,
        t: Topic,
    ) -> Result<ports::Output<M>, String> {
        ports::Output::create(f, run_id, t, false, t.as_str()).map_err(|e| e.to_string())
    }
    Ok(match s {
        Service::State(f) => Output::State(port(f, run_id, t)?),
        Service::Measurement(f) => Output::Measurement(port(f, run_id, t)?),
        Service::Estimate(f) => Output::Estimate(port(f, run_id, t)?),
        Service::Control(f) => Output::Control(port(f, run_id, t)?),
    })
}

fn input(s: &Service, t: Topic) -> Result<Input, String> {
    fn port<M: Message>(f: &PortFactory<Ipc, M, ()>, t: Topic) -> Result<ports::Input<M>, String> {
        ports::Input::subscribe(f, t.as_str()).map_err(|e| e.to_string())
    }
    Ok(match s {
        Service::State(f) => Input::State(port(f, t)?),
        Service::Measurement(f) => Input::Measurement(port(f, t)?),
        Service::Estimate(f) => Input::Estimate(port(f, t)?),
        Service::Control(f) => Input::Control(port(f, t)?),
    })
}

fn open(run_id: &str, name: &str, inp: c_int, out: c_int) -> Result<Stage, String> {
    let node = obsloop_runtime::node::create(run_id, name).map_err(|e| e.to_string())?;
    let services = Topic::LOOP
        .into_iter()
        .map(|t| service(&node, run_id, t))
        .collect::<Result<Vec<_>, _>>()?;
    // The input first (rules.start): a publisher on a topic then means its stage listens.
    let input = match inp {
        -1 => None,
        i => Some(input(&services[i as usize], topic(i)?)?),
    };
    let out_topic = topic(out)?;
    let output = output(&services[out as usize], run_id, out_topic)?;
    Ok(Stage {
        output,
        input,
        services,
        _node: node,
    })
}

/// # Safety
/// `run_id` and `name` are NUL-terminated strings.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn obsloop_stage_open(
    run_id: *const c_char,
    name: *const c_char,
    input: c_int,
    output: c_int,
) -> *mut Stage {
    if run_id.is_null() || name.is_null() {
        fail("obsloop_stage_open", "run_id or name is NULL");
        return std::ptr::null_mut();
    }
    // SAFETY: the caller passes NUL-terminated strings.
    let (run_id, name) = unsafe { (CStr::from_ptr(run_id), CStr::from_ptr(name)) };
    let (Ok(run_id), Ok(name)) = (run_id.to_str(), name.to_str()) else {
        fail("obsloop_stage_open", "run_id or name is not UTF-8");
        return std::ptr::null_mut();
    };
    match open(run_id, name, input, output) {
        Ok(s) => Box::into_raw(Box::new(s)),
        Err(e) => {
            fail("obsloop_stage_open", e);
            std::ptr::null_mut()
        }
    }
}

/// `Err` with [`fail`]'s code, naming `what`, unless the caller's `size` is the topic's `T`.
fn sized<T>(what: &str, size: usize) -> Result<(), c_int> {
    match size == size_of::<T>() {
        true => Ok(()),
        false => Err(fail(
            what,
            format!("size {size}, the topic's is {}", size_of::<T>()),
        )),
    }
}

/// Copies the `M` at `msg` into a loaned sample and sends it.
///
/// # Safety
/// `msg` points to `size` readable bytes.
unsafe fn send<M: Message>(p: &ports::Output<M>, msg: *const u8, size: usize) -> c_int {
    if let Err(rc) = sized::<M>("obsloop_stage_send", size) {
        return rc;
    }
    // SAFETY: `size` readable bytes, checked to be an `M`, which is plain data (repr(C)).
    let value = unsafe { std::ptr::read_unaligned(msg.cast::<M>()) };
    match p.send(value) {
        Ok(()) => 0,
        Err(e) => fail("obsloop_stage_send", e),
    }
}

/// Takes the oldest queued `T` into `msg` ([`ports::Input::take`]).
///
/// # Safety
/// `msg` points to `size` writable bytes.
unsafe fn receive<T: Message>(s: &ports::Input<T>, msg: *mut u8, size: usize) -> c_int {
    if let Err(rc) = sized::<T>("obsloop_stage_receive", size) {
        return rc;
    }
    match s.take() {
        Ok(Some(value)) => {
            // SAFETY: `size` writable bytes, checked to be a `T`.
            unsafe { std::ptr::write_unaligned(msg.cast::<T>(), value) };
            1
        }
        Ok(None) => 0,
        Err(e) => fail("obsloop_stage_receive", e),
    }
}

/// # Safety
/// `stage` comes from `obsloop_stage_open`; `msg` points to `size` readable bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn obsloop_stage_send(
    stage: *mut Stage,
    msg: *const u8,
    size: usize,
) -> c_int {
    // SAFETY: the caller's stage, not yet closed.
    let Some(stage) = (unsafe { stage.as_ref() }) else {
        return fail("obsloop_stage_send", "stage is NULL");
    };
    if msg.is_null() {
        return fail("obsloop_stage_send", "msg is NULL");
    }
    // SAFETY: `size` readable bytes at `msg`.
    unsafe {
        match &stage.output {
            Output::State(p) => send(p, msg, size),
            Output::Measurement(p) => send(p, msg, size),
            Output::Estimate(p) => send(p, msg, size),
            Output::Control(p) => send(p, msg, size),
        }
    }
}

/// # Safety
/// `stage` comes from `obsloop_stage_open`; `msg` points to `size` writable bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn obsloop_stage_receive(
    stage: *mut Stage,
    msg: *mut u8,
    size: usize,
) -> c_int {
    // SAFETY: the caller's stage, not yet closed.
    let Some(stage) = (unsafe { stage.as_ref() }) else {
        return fail("obsloop_stage_receive", "stage is NULL");
    };
    let Some(input) = &stage.input else {
        return fail(
            "obsloop_stage_receive",
            "the stage was opened without an input",
        );
    };
    if msg.is_null() {
        return fail("obsloop_stage_receive", "msg is NULL");
    }
    // SAFETY: `size` writable bytes at `msg`.
    unsafe {
        match input {
            Input::State(s) => receive(s, msg, size),
            Input::Measurement(s) => receive(s, msg, size),
            Input::Estimate(s) => receive(s, msg, size),
            Input::Control(s) => receive(s, msg, size),
        }
    }
}

/// # Safety
/// `stage` comes from `obsloop_stage_open`; the counts point to writable `size_t`s.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn obsloop_stage_ports(
    stage: *mut Stage,
    topic_index: c_int,
    publishers: *mut usize,
    subscribers: *mut usize,
) -> c_int {
    // SAFETY: the caller's stage, not yet closed.
    let Some(stage) = (unsafe { stage.as_ref() }) else {
        return fail("obsloop_stage_ports", "stage is NULL");
    };
    if let Err(e) = topic(topic_index) {
        return fail("obsloop_stage_ports", e);
    }
    if publishers.is_null() || subscribers.is_null() {
        return fail("obsloop_stage_ports", "a count pointer is NULL");
    }
    let (p, s) = match &stage.services[topic_index as usize] {
        Service::State(f) => counts(f),
        Service::Measurement(f) => counts(f),
        Service::Estimate(f) => counts(f),
        Service::Control(f) => counts(f),
    };
    // SAFETY: writable, checked non-NULL.
    unsafe { (*publishers, *subscribers) = (p, s) };
    0
}

fn counts<M: Message>(f: &PortFactory<Ipc, M, ()>) -> (usize, usize) {
    use iceoryx2::prelude::PortFactory as _;
    let d = f.dynamic_config();
    (d.number_of_publishers(), d.number_of_subscribers())
}

/// # Safety
/// `stage` comes from `obsloop_stage_open` and is not used again.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn obsloop_stage_close(stage: *mut Stage) {
    if !stage.is_null() {
        // SAFETY: made by Box::into_raw in obsloop_stage_open, closed once.
        drop(unsafe { Box::from_raw(stage) });
    }
}
