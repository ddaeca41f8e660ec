//! What the client commands share with each other and with the server: how they connect (address,
//! TLS, bearer token) and the encoding of scenes and maps as requests.

pub mod connect;
pub mod encode;
