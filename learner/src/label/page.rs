//! The labelling page: one self-contained HTML file (its script and style inline; nothing fetched from
//! outside the server).

pub const PAGE: &str = include_str!("page.html");
