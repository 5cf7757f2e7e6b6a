# interplan agents for long-tail splits (interPlan's default), log replay for regular splits
name: auto
