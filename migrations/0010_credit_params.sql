-- The credit rule's parameters (JSON, as the other *_params; `{}` for rows recorded before they
-- were kept, whose rule then had its defaults unless the experiment file set them), so that a
-- replay credits by the window the run had (a `delay-window` rule's min_s and max_s).
ALTER TABLE runs ADD COLUMN credit_params TEXT NOT NULL DEFAULT '{}';
