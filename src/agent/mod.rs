//! The agent of Deep ICAC (§III-B, §IV): the replay buffers now; the burn networks and CACLA next.

pub mod replay;
