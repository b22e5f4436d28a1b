"""limits shared by every server: counters of the rate limit and the lockout; one active job per campaign

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-24
"""
from alembic import op
import sqlalchemy as sa


revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None

ACTIVE = "status IN ('queued', 'running')"


def upgrade() -> None:
    op.create_table(
        'limit_counters',
        sa.Column('key', sa.String(length=200), primary_key=True),
        sa.Column('started', sa.Float(), nullable=False),
        sa.Column('count', sa.Integer(), nullable=False),
    )
    op.create_index('one_active_job_per_campaign', 'jobs', ['campaign_id'], unique=True,
                    sqlite_where=sa.text(ACTIVE), postgresql_where=sa.text(ACTIVE))


def downgrade() -> None:
    op.drop_index('one_active_job_per_campaign', table_name='jobs')
    op.drop_table('limit_counters')
