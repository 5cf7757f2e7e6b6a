# LQR tracker + kinematic bicycle (nuPlan's default ego controller)
name: two_stage
