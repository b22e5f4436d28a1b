"""uploads: the API key that created each (open uploads are capped per key) and when its bytes last
landed (idle uploads expire)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25
"""
from alembic import op
import sqlalchemy as sa


revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('uploads') as batch:
        batch.add_column(sa.Column('api_key_id', sa.String(length=32), nullable=True))
        batch.add_column(sa.Column('active_at', sa.DateTime(timezone=True), nullable=True))
        batch.create_index('ix_uploads_api_key_id', ['api_key_id'])
        batch.create_foreign_key('fk_uploads_api_key_id', 'api_keys', ['api_key_id'], ['id'], ondelete='SET NULL')


def downgrade() -> None:
    with op.batch_alter_table('uploads') as batch:
        batch.drop_constraint('fk_uploads_api_key_id', type_='foreignkey')
        batch.drop_index('ix_uploads_api_key_id')
        batch.drop_column('active_at')
        batch.drop_column('api_key_id')
