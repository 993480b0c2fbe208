-- Per-recipient progress of an email. The server may refuse some recipients of an email and
-- accept the others: the email is then delivered to those it accepted, and
-- * pending_to holds the recipients it refused for now (4xx), to be tried again with the
--   notifier's backoff: a JSON array of addresses, NULL for "every recipient in
--   recipients_json" (every email queued before this column existed);
-- * refused_to records the recipients it refused for good (5xx) with the server's reply, one
--   `address (code text)` per line, NULL when there were none. It stays when the email is sent,
--   so that `status` and an audit can tell who did not get it.
-- Same portability rules as the first migration.
ALTER TABLE outbox ADD COLUMN pending_to TEXT;
ALTER TABLE outbox ADD COLUMN refused_to TEXT;
