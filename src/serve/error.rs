//! Why one scene got no forecast, as one value that becomes a gRPC status (unary) or an in-band
//! `Error` (streams), so both paths report the same code, field and message.
//!
//! The serving pipeline (admission, queue, engine, service) says what *kind* of failure it met;
//! which gRPC code a kind is answered with is written once, in [`ErrorKind::code`].

use tonic::Code;

use super::pb;

/// What went wrong, as far as a client is concerned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// The request is wrong (a field out of range or shape): fix it, do not retry it as it is.
    Invalid,
    /// The request names something the server does not hold (a map id).
    NotFound,
    /// The server holds all it may, or would answer too late: retry later or elsewhere.
    Overloaded,
    /// One thing in the request is larger than a server limit allows (a map larger than the store).
    TooLarge,
    /// The deadline passed, or is shorter than one scene takes here.
    Deadline,
    /// The server is shutting down: retry on another.
    Unavailable,
    /// The model failed on this scene alone, or a server bug; never for bad input.
    Internal,
}

impl ErrorKind {
    /// The gRPC code each kind is answered with: the one table of it.
    pub fn code(self) -> Code {
        match self {
            ErrorKind::Invalid => Code::InvalidArgument,
            ErrorKind::NotFound => Code::NotFound,
            ErrorKind::Overloaded | ErrorKind::TooLarge => Code::ResourceExhausted,
            ErrorKind::Deadline => Code::DeadlineExceeded,
            ErrorKind::Unavailable => Code::Unavailable,
            ErrorKind::Internal => Code::Internal,
        }
    }
}

/// A failed scene: what kind of failure, the offending request field (if one is at fault) and the
/// reason.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{}", self.message())]
pub struct ServeError {
    pub kind: ErrorKind,
    /// Proto field path, e.g. `agents[3].history[12].x`; empty when no field is at fault.
    pub field: String,
    pub problem: String,
}

impl ServeError {
    pub fn new(kind: ErrorKind, problem: impl Into<String>) -> Self {
        ServeError {
            kind,
            field: String::new(),
            problem: problem.into(),
        }
    }

    /// `field` is at fault.
    pub fn at(kind: ErrorKind, field: impl Into<String>, problem: impl Into<String>) -> Self {
        ServeError {
            kind,
            field: field.into(),
            problem: problem.into(),
        }
    }

    pub fn invalid(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self::at(ErrorKind::Invalid, field, problem)
    }

    pub fn overloaded(problem: impl Into<String>) -> Self {
        Self::new(ErrorKind::Overloaded, problem)
    }

    pub fn deadline(problem: impl Into<String>) -> Self {
        Self::new(ErrorKind::Deadline, problem)
    }

    pub fn unavailable(problem: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unavailable, problem)
    }

    pub fn internal(problem: impl Into<String>) -> Self {
        Self::new(ErrorKind::Internal, problem)
    }

    /// The gRPC code the client gets.
    pub fn code(&self) -> Code {
        self.kind.code()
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
        tonic::Status::new(self.code(), self.message())
    }

    pub fn to_proto(&self) -> pb::Error {
        pb::Error {
            // The proto enum mirrors the gRPC codes' numbers (for the codes the table uses).
            code: self.code() as i32,
            message: self.message(),
            field: self.field.clone(),
        }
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

        let e = ServeError::overloaded("queue full");
        assert_eq!(e.message(), "queue full");
        assert_eq!(e.to_proto().code, pb::StatusCode::ResourceExhausted as i32);
        assert_eq!(code_label(e.code()), "RESOURCE_EXHAUSTED");
    }

    /// Every kind is answered with a code the proto's `StatusCode` names, with the same number.
    #[test]
    fn every_kind_maps_to_a_code_of_the_proto() {
        use ErrorKind::*;
        for kind in [
            Invalid,
            NotFound,
            Overloaded,
            TooLarge,
            Deadline,
            Unavailable,
            Internal,
        ] {
            let code = kind.code();
            let proto = pb::StatusCode::try_from(code as i32).unwrap();
            assert_eq!(
                proto.as_str_name().strip_prefix("STATUS_CODE_"),
                Some(code_label(code)),
                "{kind:?}"
            );
        }
    }
}
