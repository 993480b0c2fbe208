-- Which relay accepted a sent email: 'primary', or 'fallback' ([smtp.fallback]) when the first
-- relay did not accept it (its failure is then kept in last_error). NULL for emails sent before
-- this column existed.
ALTER TABLE outbox ADD COLUMN sent_via TEXT CHECK (sent_via IN ('primary', 'fallback'));
