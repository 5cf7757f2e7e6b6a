name: sequential
