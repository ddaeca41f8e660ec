//! Why one scene got no forecast, as one value that becomes a gRPC status (unary) or an in-band
//! `Error` (streams), so both paths report the same code, field and message.

use tonic::Code;

use super::pb;

/// A failed scene: the gRPC code, the offending request field (if one is at fault) and the reason.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{}", self.message())]
pub struct ServeError {
    pub code: Code,
    /// Proto field path, e.g. `agents[3].history[12].x`; empty when no field is at fault.
    pub field: String,
    pub problem: String,
}

impl ServeError {
    pub fn new(code: Code, problem: impl Into<String>) -> Self {
        ServeError {
            code,
            field: String::new(),
            problem: problem.into(),
        }
    }

    pub fn invalid(field: impl Into<String>, problem: impl Into<String>) -> Self {
        ServeError {
            code: Code::InvalidArgument,
            field: field.into(),
            problem: problem.into(),
        }
    }

    /// `field: problem`, or the problem alone when no field is at fault.
    pub fn message(&self) -> String {
        if self.field.is_empty() {
            self.problem.clone()
        } else {
            format!("{}: {}", self.field, self.problem)
        }
    }

    pub fn to_status(&self) -> tonic::Status {
        tonic::Status::new(self.code, self.message())
    }

    pub fn to_proto(&self) -> pb::Error {
        pb::Error {
            code: status_code(self.code) as i32,
            message: self.message(),
            field: self.field.clone(),
        }
    }
}

/// The proto enum value of a gRPC code (the enum mirrors the codes the service uses; any other code
/// is reported as INTERNAL, which the service never produces).
fn status_code(code: Code) -> pb::StatusCode {
    match code {
        Code::Ok => pb::StatusCode::Ok,
        Code::Cancelled => pb::StatusCode::Cancelled,
        Code::InvalidArgument => pb::StatusCode::InvalidArgument,
        Code::DeadlineExceeded => pb::StatusCode::DeadlineExceeded,
        Code::NotFound => pb::StatusCode::NotFound,
        Code::ResourceExhausted => pb::StatusCode::ResourceExhausted,
        Code::Unavailable => pb::StatusCode::Unavailable,
        _ => pb::StatusCode::Internal,
    }
}

/// The label of a code in metrics: `OK`, `INVALID_ARGUMENT`, …
pub fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_and_proto_carry_the_same_code_field_and_message() {
        let e = ServeError::invalid("agents[0].history[3].x", "is not finite (NaN)");
        let status = e.to_status();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert_eq!(
            status.message(),
            "agents[0].history[3].x: is not finite (NaN)"
        );
        let p = e.to_proto();
        assert_eq!(p.code, pb::StatusCode::InvalidArgument as i32);
        assert_eq!(p.code, Code::InvalidArgument as i32);
        assert_eq!(p.field, "agents[0].history[3].x");
        assert_eq!(p.message, status.message());

        let e = ServeError::new(Code::ResourceExhausted, "queue full");
        assert_eq!(e.message(), "queue full");
        assert_eq!(e.to_proto().code, Code::ResourceExhausted as i32);
        assert_eq!(code_label(e.code), "RESOURCE_EXHAUSTED");
    }
}
