"""Alembic environment. lrlbench runs migrations itself (`Store.upgrade`, `lrlbench db upgrade`)
on a connection it has already opened and locked, passed in `config.attributes["connection"]`,
so a migration shares the caller's transaction: it is applied whole or not at all."""

from alembic import context

from lrlbench.db.models import Base

connection = context.config.attributes["connection"]
# render_as_batch: SQLite cannot ALTER most things, so Alembic rebuilds the table instead.
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                  transactional_ddl=True)
with context.begin_transaction():
    context.run_migrations()
