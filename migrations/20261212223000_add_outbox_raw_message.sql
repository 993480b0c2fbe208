-- The formatted email (headers, text, HTML and the inline PNGs) as composed in the epoch's
-- transaction, so every delivery attempt sends the same bytes with the same Message-ID.
ALTER TABLE outbox ADD COLUMN raw_message BLOB;
