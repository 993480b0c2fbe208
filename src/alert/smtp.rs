//! SMTP delivery (placeholder).
