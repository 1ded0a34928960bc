//! The hand-off of a new design to the real-time loop: two preallocated
//! single-slot wait-free queues (`rtrb`). The tuning thread pushes a
//! [`Retune`] into the first; the engine, at the start of a tick
//! ([`crate::engine::Engine::tick`]), pops it, swaps the design in
//! (`Engine::swap_design`) and pushes an [`Applied`] with the tick and the
//! *old* design into the second (a `Design` owns no memory, so nothing is
//! freed either way; the old one lets the tuning side see what was
//! replaced), and the loop never waits: an empty queue is one failed pop
//! per tick.

use sbw_control::{Design, DesignError};

/// A new design for the loop.
#[derive(Debug, Clone, Copy)]
pub struct Retune {
    /// The design.
    pub design: Design,
    /// The key whose change it carries (for the event).
    pub key: &'static str,
}

/// What the loop did with a [`Retune`].
#[derive(Debug, Clone, Copy)]
pub struct Applied {
    /// The tick that ran first with the new design (it was swapped in
    /// before this tick's step).
    pub tick: u64,
    /// The design generation after the swap.
    pub generation: u32,
    /// `Ok(old design)`, or the refused new design and why.
    pub result: Result<Design, (Design, Refusal)>,
}

/// Why the loop did not swap a design in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// The controller refused it (a different period or plant).
    Design(DesignError),
    /// The engine is not enabling or active (init, fault, stopping): a
    /// faulted or stopping loop takes no new tuning.
    NotRunning(crate::engine::State),
}

/// The loop has not taken the previous design yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlotFull;

/// The loop's end: owned by the engine.
pub struct DesignInbox {
    pub(crate) rx: rtrb::Consumer<Retune>,
    pub(crate) tx: rtrb::Producer<Applied>,
}

/// The tuning thread's end.
pub struct DesignOutbox {
    tx: rtrb::Producer<Retune>,
    rx: rtrb::Consumer<Applied>,
}

/// A linked pair, one slot each way (one change in flight at a time).
pub fn design_link() -> (DesignOutbox, DesignInbox) {
    let (tx, rx) = rtrb::RingBuffer::new(1);
    let (atx, arx) = rtrb::RingBuffer::new(1);
    (DesignOutbox { tx, rx: arx }, DesignInbox { rx, tx: atx })
}

impl DesignOutbox {
    /// Hands `r` to the loop; refused (`r` dropped: the caller keeps its
    /// own copy of the design) when the previous one has not been taken
    /// yet.
    pub fn send(&mut self, r: Retune) -> Result<(), SlotFull> {
        self.tx.push(r).map_err(|_| SlotFull)
    }

    /// The loop's answer, if it has answered.
    pub fn answer(&mut self) -> Option<Applied> {
        self.rx.pop().ok()
    }

    /// Whether the loop's end is gone (the engine was dropped).
    pub fn loop_gone(&self) -> bool {
        self.tx.is_abandoned()
    }
}
