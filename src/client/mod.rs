//! What the client commands share with the server: the encoding of scenes and maps as requests.

pub mod encode;
