//! Statuses that tonic itself produces while reading a request message (before any handler sees it),
//! restated so that a client learns what was wrong with what it sent: a message that does not decode
//! is the client's fault (INVALID_ARGUMENT, not tonic's INTERNAL), and one over the size limit is
//! RESOURCE_EXHAUSTED naming the limit (not tonic's OUT_OF_RANGE).
//!
//! Unary calls fail inside tonic's generated server code, so [`client_response`] rewrites the
//! trailers-only response tonic builds (it carries its `Status` as an extension); a `Predict` stream
//! meets the same statuses on `Streaming::message`, where the service calls [`client_status`].

use tonic::codegen::http;
use tonic::{Code, Status};

/// How tonic's prost codec starts the message of a decode error.
const DECODE_ERROR: &str = "failed to decode Protobuf message";

/// `status` as the client should see it. The service never produces OUT_OF_RANGE, nor an INTERNAL
/// that starts like a decode error, so only tonic's own statuses change.
pub fn client_status(status: Status) -> Status {
    match status.code() {
        Code::OutOfRange => Status::resource_exhausted(format!(
            "the request message is over the size limit (--max-message-mib): {}",
            status.message().trim_start_matches("Error, ")
        )),
        Code::Internal if status.message().starts_with(DECODE_ERROR) => {
            Status::invalid_argument(format!(
                "the request message is not a valid protobuf of its type: {}",
                status.message()
            ))
        }
        _ => status,
    }
}

/// A response with its status rewritten by [`client_status`] (a tower `map_response` function).
pub fn client_response<B>(mut response: http::Response<B>) -> http::Response<B> {
    let Some(status) = response.extensions().get::<Status>() else {
        return response;
    };
    let code = status.code();
    let fixed = client_status(status.clone());
    if fixed.code() == code {
        return response;
    }
    let headers = response.headers_mut();
    for name in [
        Status::GRPC_STATUS,
        Status::GRPC_MESSAGE,
        Status::GRPC_STATUS_DETAILS,
    ] {
        headers.remove(name);
    }
    match fixed.add_header(headers) {
        Ok(()) => {
            response.extensions_mut().insert(fixed);
        }
        // Cannot happen for these ASCII messages; the original headers are gone, so say INTERNAL.
        Err(_) => {
            let _ = Status::internal("cannot encode the status").add_header(headers);
        }
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tonics_decode_statuses_become_the_clients_fault() {
        let s = client_status(Status::out_of_range(
            "Error, decoded message length too large: found 3000000 bytes, the limit is: 2097152 bytes",
        ));
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(s.message().contains("--max-message-mib"), "{}", s.message());
        assert!(s.message().contains("2097152 bytes"), "{}", s.message());

        let s = client_status(Status::internal(
            "failed to decode Protobuf message: invalid wire type",
        ));
        assert_eq!(s.code(), Code::InvalidArgument);

        let own = Status::internal("the model failed: x");
        assert_eq!(client_status(own).code(), Code::Internal);

        let response = client_response(
            Status::out_of_range("Error, decoded message length too large").into_http::<()>(),
        );
        let status = Status::from_header_map(response.headers()).unwrap();
        assert_eq!(status.code(), Code::ResourceExhausted);
        assert_eq!(
            response.extensions().get::<Status>().unwrap().code(),
            Code::ResourceExhausted
        );
    }
}
